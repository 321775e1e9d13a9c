"""Does STEAM beat CS-PIBT, and do they add up? (studies/steam_vs_cs_pibt.md)

Same episodes for every row: policy, +STEAM, +CS-PIBT, +CS-PIBT+STEAM, and the same four with the
stall escape (K=3), on benchmark mazes (32/48/64 agents, first E maps, seed 0) and the warehouse
(96/128/192 agents, seeds 0..E-1); soft collisions, on_target nothing, 128 steps, argmax actions.
Prints one markdown table per cell set (mean ± 95% CI) and writes the per-episode records.

    python experiments/studies/shield_comparison.py --policy greedy --episodes 32
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from steam_jax import evaluation, maps, report
from steam_jax.env import EnvConfig
from steam_jax.eval_plan import Arm, EvalPlan
from steam_jax.steam import FIXED_BUFFERS, SteamConfig

HERE = Path(__file__).resolve().parent
RESULTS = HERE.parent / "results"  # experiments/results: every script's outputs
VARIANTS = [  # (suffix, steam, shield, stall)
    ("", False, None, 0),
    ("+STEAM", True, None, 0),
    ("+CS-PIBT", False, "cs-pibt", 0),
    ("+CS-PIBT+STEAM", True, "cs-pibt", 0),
    ("+stall3", False, None, 3),
    ("+STEAM+stall3", True, None, 3),
    ("+CS-PIBT+stall3", False, "cs-pibt", 3),
    ("+CS-PIBT+STEAM+stall3", True, "cs-pibt", 3),
]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="greedy", choices=["greedy", "mapf-gpt"])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--sets", default="mazes,warehouse")
    ap.add_argument("--variants", default="all", help="comma-separated suffixes (e.g. ',+STEAM') or 'all'")
    ap.add_argument("--chunk-size", type=int, default=32)
    ap.add_argument("--action-mode", default="argmax", choices=["argmax", "sample"])
    ap.add_argument("--maze-agents", default="32,48,64")
    ap.add_argument("--warehouse-agents", default="96,128,192")
    ap.add_argument("--out", default=str(RESULTS / "shield_comparison.json"))
    args = ap.parse_args(argv)
    cfg = EnvConfig("soft", "nothing", 128, 5)
    variants = VARIANTS if args.variants == "all" else [v for v in VARIANTS if v[0] in args.variants.split(",")]
    cells = []
    if "mazes" in args.sets:
        m = maps.benchmark_maps("mazes")
        first = {k: m[k] for k in list(m)[: args.episodes]}
        cells.append(("mazes", evaluation.make_specs(first, [int(x) for x in args.maze_agents.split(",")], [0])))
    if "warehouse" in args.sets:
        w = maps.benchmark_maps("warehouse")
        cells.append(("warehouse", evaluation.make_specs(w, [int(x) for x in args.warehouse_agents.split(",")], range(args.episodes))))
    records = []
    out_md = []
    for set_name, specs in cells:
        set_records = []
        for suffix, steam_on, shield, stall in variants:
            alias = args.policy + suffix
            arm = Arm(alias, args.policy, checkpoint=args.checkpoint,
                      steam=SteamConfig.paper(**FIXED_BUFFERS) if steam_on else None,
                      shield=shield, stall_escape=stall, action_mode=args.action_mode)
            t0 = time.time()
            res = evaluation.evaluate(EvalPlan(cfg, specs, (arm,), chunk_size=args.chunk_size))
            for r in res:
                r["env_grid_search"]["set"] = set_name
            set_records += res
            print(f"[{set_name}] {alias}: {time.time() - t0:.0f} s", flush=True)
        records += set_records
        rows = evaluation.summarize(set_records, keys=("CSR", "ISR", "SoC", "makespan", "runtime_per_step"))
        n_cells = len({s.num_agents for s in specs})
        out_md.append(f"### {set_name} ({len(specs) // n_cells} episodes per cell, {args.action_mode} actions)\n")
        out_md.append(report.summary_table(rows, keys=("CSR", "ISR", "SoC", "makespan", "runtime_per_step")))
        print("\n".join(out_md[-2:]), flush=True)
        evaluation.write_json_atomic(args.out, records)
    print("\n\n" + "\n\n".join(out_md))


if __name__ == "__main__":
    main()
