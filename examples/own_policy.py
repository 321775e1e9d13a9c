"""Bring your own policy to STEAM: write init/apply, register it by name, then wrap it with STEAM,
evaluate it, and run it from the command line like a built-in policy.

    python examples/own_policy.py            # 8 random maps, 32 agents, 128 steps
    python examples/own_policy.py --tiny     # 2 maps, 4 agents, 32 steps
"""

from __future__ import annotations

import argparse

import jax.numpy as jnp

import steam_jax as sj
from steam_jax import cli
from steam_jax.types import MOVES


def make_polite_greedy(*, courtesy: float = 1.0) -> sj.Policy:
    """Descend the cost-to-go ``obs.fields`` (STEAM's corrected fields when wrapped), with a penalty
    ``courtesy`` on moves into a cell another active agent stands on now."""

    def apply(params, state, obs, key):
        del key
        h, w = obs.obstacles.shape
        nxt = obs.positions[:, None, :] + MOVES[None]  # (N, 5, 2): the cell of each action
        inside = (nxt[..., 0] >= 0) & (nxt[..., 0] < h) & (nxt[..., 1] >= 0) & (nxt[..., 1] < w)
        nxt = jnp.clip(nxt, 0, jnp.array([h - 1, w - 1]))
        blocked = ~inside | obs.obstacles[nxt[..., 0], nxt[..., 1]]
        nxt = jnp.where(blocked[..., None], obs.positions[:, None, :], nxt)  # a blocked move stays put
        agent = jnp.arange(obs.positions.shape[0])[:, None]
        cost = obs.fields[agent, nxt[..., 0], nxt[..., 1]]  # (N, 5) cost-to-go after each action
        cost = jnp.where(jnp.isfinite(cost), cost, 1e6)
        occupied = jnp.zeros((h, w), bool).at[obs.positions[:, 0], obs.positions[:, 1]].max(obs.active)
        taken = occupied[nxt[..., 0], nxt[..., 1]] & (jnp.arange(5) > 0)  # waiting is never impolite
        return -(cost + params["courtesy"] * taken).astype(jnp.float32), state

    return sj.Policy(init=lambda params, obs, key: (), apply=apply, params={"courtesy": jnp.float32(courtesy)},
                     name="polite-greedy")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="the smallest size (tests run it)")
    a = p.parse_args(argv)
    num_maps, agents, steps = (2, 4, 32) if a.tiny else (8, 32, 128)

    # by name for make_policy, evaluation plans, eval configs and `steam-jax eval --policy`
    sj.register_policy("polite-greedy", make_polite_greedy, description="example: greedy that avoids occupied cells")

    cfg = sj.EnvConfig(max_episode_steps=steps)
    maps = {f"random-{s}": sj.random_map(s, 16, 16, 0.2) for s in range(num_maps)}
    specs = sj.make_specs(maps, agents=[agents], seeds=[0])
    # a plan names it with its builder's option, alone and wrapped with STEAM (STEAM sees only the protocol)
    arms = (sj.Arm("polite-greedy", "polite-greedy", options={"courtesy": 2.0}),
            sj.Arm("polite-greedy+steam", "polite-greedy", options={"courtesy": 2.0}, steam=sj.SteamConfig()))
    records = sj.evaluate(sj.EvalPlan(cfg, specs, arms), progress=False)
    keys = ("CSR", "ISR", "SoC")
    print(sj.format_table(sj.summarize(records, keys=keys), keys=keys))

    # the command line takes it too, in this process (or from an installed package's entry point)
    cli.main(["eval", "--generator", "random", "--size", "16", "--density", "0.2", "--num-maps", str(num_maps),
              "--agents", str(agents), "--max-steps", str(steps), "--policy", "polite-greedy", "--policy-option",
              "courtesy=2.0", "--compare-steam", "--quiet"])


if __name__ == "__main__":
    main()
