"""Quickstart: the greedy baseline and the shipped MAPF-GPT, each with and without STEAM, on regenerated
POGEMA benchmark mazes (exact pogema tasks), with a table of mean ± 95 % CI.

    python examples/quickstart.py            # 8 mazes, 32 agents, 128 steps
    python examples/quickstart.py --tiny     # 2 mazes, 4 agents, 32 steps
"""

from __future__ import annotations

import argparse

import steam_jax as sj


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="the smallest size (tests run it)")
    a = p.parse_args(argv)
    num_maps, agents, steps = (2, 4, 32) if a.tiny else (8, 32, 128)

    cfg = sj.EnvConfig(max_episode_steps=steps)
    mazes = dict(list(sj.benchmark_maps("mazes").items())[:num_maps])
    specs = sj.make_specs(mazes, agents=[agents], seeds=[0])  # maps x agents x seeds
    records = []
    for name in ("greedy", "mapf-gpt"):  # mapf-gpt: the shipped checkpoint, sampling as the official inference
        base = sj.make_policy(name, max_episode_steps=steps)
        for policy in (base, sj.wrap(base, sj.SteamConfig(episode_steps=steps))):
            # one jitted, vmapped rollout per chunk of episodes; records in pogema-toolbox's layout
            records += sj.evaluate_policy(cfg, policy, policy.params, specs, algorithm=policy.name, progress=False)
    keys = ("CSR", "ISR", "SoC", "makespan")
    print(f"{len(specs)} episodes per algorithm, {agents} agents, {steps} steps; mean ± 95% CI")
    print(sj.format_table(sj.summarize(records, keys=keys), keys=keys))


if __name__ == "__main__":
    main()
