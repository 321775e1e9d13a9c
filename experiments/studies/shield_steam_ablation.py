"""Why does STEAM subtract on top of CS-PIBT for a MAPF-GPT checkpoint on mazes? (studies/steam_vs_cs_pibt.md)

The 4-episode model-card grid showed model+CS-PIBT+STEAM *below* model+CS-PIBT on mazes 48/64 agents
(the opposite of the greedy policy). This script (a) re-measures both arms with more episodes and
(b) switches STEAM's modules off one at a time on top of the shield, to see which one costs.

Arms (same episodes and, per episode index, the same PRNG key): model+CS-PIBT, +STEAM (all modules),
and +STEAM without its temporal, its emergent or its spatial module (``--arms`` picks a subset).
Benchmark mazes (first E maps, seed 0) or, with ``--set warehouse``, the warehouse (seeds 0..E-1);
soft collisions, on_target nothing, 128 steps, sampled actions, STEAM at the paper defaults.
Prints the table (mean ± 95% CI) and each arm's ISR minus model+CS-PIBT's, paired by episode.
Each finished (agents, arm) cell is written to ``--out`` at once, so an interrupted run resumes.

    python experiments/studies/shield_steam_ablation.py --episodes 16 --agents 48,64
    python experiments/studies/shield_steam_ablation.py --set warehouse --episodes 4 --agents 192 \
        --arms model+CS-PIBT,model+CS-PIBT+STEAM,model+CS-PIBT+STEAM-spatial
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "eval"))

from model_card_eval import KEYS, cell_specs, load_records  # noqa: E402

from steam_jax import evaluation, report, resumable  # noqa: E402
from steam_jax.env import EnvConfig  # noqa: E402
from steam_jax.eval_plan import Arm, EvalPlan  # noqa: E402
from steam_jax.policies.mapf_gpt.checkpoint import default_checkpoint  # noqa: E402
from steam_jax.steam import SteamConfig  # noqa: E402

HERE = Path(__file__).resolve().parent
RESULTS = HERE.parent / "results"  # experiments/results: every script's outputs
# The 2026-12-15 arms ran STEAM's defaults of then: H = 16 and the 'enter' corrected field (pinned
# here; studies/steam_fidelity.md also deduplicated the cover's pairs and stopped the cover from choosing parked agents).
OLD = SteamConfig(horizon=16, corrected_field="enter")
ARMS = [  # (alias, STEAM config or None); the shield is on in every arm
    ("model+CS-PIBT", None),
    ("model+CS-PIBT+STEAM", OLD),
    ("model+CS-PIBT+STEAM-temporal", dataclasses.replace(OLD, temporal=False)),
    ("model+CS-PIBT+STEAM-emergent", dataclasses.replace(OLD, emergent=False)),
    # No re-routing; the temporal module still delays only at the points a probe could not re-route
    # (the paper's split), so this arm is "temporal on residual points + emergent".
    ("model+CS-PIBT+STEAM-spatial", dataclasses.replace(OLD, spatial=False)),
    # studies/steam_fidelity.md: the corrected field in its 'exit' form (a penalised cell is uphill), then with the
    # paper's full-path horizon as well
    ("model+CS-PIBT+STEAM-exit", dataclasses.replace(OLD, corrected_field="exit")),
    ("model+CS-PIBT+STEAM-exit-full", dataclasses.replace(OLD, corrected_field="exit", horizon="full")),
]


def paired_table(records) -> str:
    """ISR of each arm minus model+CS-PIBT's on the same episode (same map, same key), mean ± 95% CI."""
    rows = []
    for n in sorted({r["env_grid_search"]["num_agents"] for r in records}):
        cell = [r for r in records if r["env_grid_search"]["num_agents"] == n]
        ref = [r for r in cell if r["algorithm"] == ARMS[0][0]]
        rows += [([n, alias], [([r for r in cell if r["algorithm"] == alias], ref)]) for alias, _ in ARMS[1:]]
    return report.paired_table(["num_agents", "arm"], rows, [f"− {ARMS[0][0]} (paired)"], ("ISR",),
                               header=lambda p, k: f"{k} {p}", count_head="episodes")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=None, help="MAPF-GPT msgpack (default: the package default)")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--set", default="mazes", choices=["mazes", "warehouse"])
    ap.add_argument("--agents", default="48,64")
    ap.add_argument("--arms", default="all", help="comma-separated aliases, or 'all'")
    ap.add_argument("--out", default=None, help="default: results/shield_steam_ablation[_warehouse].json")
    ap.add_argument("--md", default=None, help="also write the table to this markdown file")
    args = ap.parse_args(argv)
    ckpt = args.checkpoint or default_checkpoint()
    arms = ARMS if args.arms == "all" else [a for a in ARMS if a[0] in args.arms.split(",")]
    unknown = set(args.arms.split(",")) - {a[0] for a in ARMS} if args.arms != "all" else set()
    if unknown or not arms or arms[0][0] != ARMS[0][0]:
        raise SystemExit(f"--arms: unknown {sorted(unknown)} or missing the reference arm {ARMS[0][0]!r}; "
                         f"choose from {[a[0] for a in ARMS]}")
    setting = {"checkpoint": Path(ckpt).name, "sha256": resumable.file_digest(ckpt), "episodes": args.episodes,
               "action_mode": "sample", "set": args.set}
    suffix = "" if args.set == "mazes" else f"_{args.set}"
    out = Path(args.out or RESULTS / f"shield_steam_ablation{suffix}.json")
    records = load_records(out, setting)
    done = {(r["env_grid_search"]["num_agents"], r["algorithm"]) for r in records}
    cfg = EnvConfig("soft", "nothing", 128, 5)
    for n in [int(x) for x in args.agents.split(",")]:
        for alias, steam_cfg in arms:
            if (n, alias) in done:
                continue
            arm = Arm(alias, "mapf-gpt", checkpoint=ckpt, steam=steam_cfg, shield="cs-pibt", action_mode="sample")
            t0 = time.time()
            res = evaluation.evaluate(EvalPlan(cfg, cell_specs(args.set, n, args.episodes), (arm,), chunk_size=args.episodes),
                                      progress=False)
            records += res
            evaluation.write_json_atomic(str(out), {"setting": setting, "records": records})
            row = evaluation.summarize(res, keys=("CSR", "ISR"))[0]
            print(f"[{args.set}-{n}] {alias}: CSR {row['CSR'][0]:.3f} ISR {row['ISR'][0]:.3f} ({time.time() - t0:.0f} s)", flush=True)
    order = {a[0]: i for i, a in enumerate(ARMS)}
    rows = sorted(evaluation.summarize(records, keys=KEYS), key=lambda r: (r["num_agents"], order[r["algorithm"]]))
    text = (f"Checkpoint `{setting['checkpoint']}` (sha256 {setting['sha256'][:12]}…), benchmark {args.set}, "
            f"{args.episodes} episodes per cell, sampled actions; ± = 95% CI over episodes.\n\n" + report.summary_table(rows, keys=KEYS)
            + "\n\n" + paired_table(records))
    print("\n" + text)
    if args.md:
        Path(args.md).write_text(text + "\n")


if __name__ == "__main__":
    main()
