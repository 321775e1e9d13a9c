"""A STEAM hyper-parameter sweep: every (alpha, gamma_time) setting of a grid runs in ONE compiled
function (the traced SteamParams are vmapped), on the same episodes, with the best setting printed.

    python examples/steam_sweep.py           # 3 x 3 grid, 8 random maps, 32 agents, 128 steps
    python examples/steam_sweep.py --tiny    # 2 x 2 grid, 2 maps, 4 agents, 32 steps
"""

from __future__ import annotations

import argparse

import steam_jax as sj


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="the smallest size (tests run it)")
    a = p.parse_args(argv)
    num_maps, agents, steps = (2, 4, 32) if a.tiny else (8, 32, 128)
    grid = {"alpha": [0.0, 1.0], "gamma_time": [0.0, 4.0]} if a.tiny else \
        {"alpha": [0.0, 0.3, 1.0], "gamma_time": [0.0, 4.0, 8.0]}

    cfg = sj.EnvConfig(max_episode_steps=steps)
    maps = {f"random-{s}": sj.random_map(s, 16, 16, 0.2) for s in range(num_maps)}
    specs = sj.make_specs(maps, agents=[agents], seeds=[0])
    # one arm: greedy + STEAM, its traced params swept over the Cartesian product of the grid
    arm = sj.Arm("greedy-STEAM", "greedy", steam=sj.SteamConfig(), sweep=grid)
    records = sj.evaluate(sj.EvalPlan(cfg, specs, (arm,)), progress=False)

    keys = ("CSR", "ISR", "SoC")
    rows = sj.summarize(records, keys=keys)  # one row per setting ('greedy-STEAM[alpha=..,gamma_time=..]')
    print(f"{len(rows)} settings x {len(specs)} episodes in one compiled function; mean ± 95% CI")
    print(sj.format_table(rows, keys=keys))
    best = max(rows, key=lambda r: (r["CSR"][0], r["ISR"][0], -r["SoC"][0]))
    print(f"best: {best['algorithm']}")


if __name__ == "__main__":
    main()
