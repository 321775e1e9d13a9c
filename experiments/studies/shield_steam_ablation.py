"""Why does STEAM subtract on top of CS-PIBT for a MAPF-GPT checkpoint on mazes? (studies/steam_vs_cs_pibt.md)

The 4-episode model-card grid showed model+CS-PIBT+STEAM *below* model+CS-PIBT on mazes 48/64 agents
(the opposite of the greedy policy). This script (a) re-measures both arms with more episodes and
(b) switches STEAM's modules off one at a time on top of the shield, to see which one costs.

Arms (same episodes and, per episode index, the same PRNG key): model+CS-PIBT, +STEAM (all modules),
and +STEAM without its temporal, its emergent or its spatial module (``--arms`` picks a subset).
Benchmark mazes (first E maps, seed 0; ``--set random``: random maps), or with ``--set warehouse`` the warehouse (seeds 0..E-1);
soft collisions, on_target nothing, 128 steps, sampled actions, STEAM at the paper defaults.
Prints the table (mean ± 95% CI), each arm's ISR minus model+CS-PIBT's, paired by episode, and what
STEAM did per episode (its counters). ``--shield none`` runs the same arms without the shield.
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
from steam_jax.steam import FIXED_BUFFERS, SteamConfig  # noqa: E402

HERE = Path(__file__).resolve().parent
RESULTS = HERE.parent / "results"  # experiments/results: every script's outputs
# The 2026-12-15 arms ran STEAM's defaults of then: H = 16 and the 'enter' corrected field (pinned
# here; studies/steam_fidelity.md also deduplicated the cover's pairs and stopped the cover from choosing parked agents).
OLD = SteamConfig.paper(**FIXED_BUFFERS, horizon=16, corrected_field="enter")
ARMS = [  # (alias, STEAM config or None); the shield is on in every arm (``--shield none``: see arms_for)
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
    # Today's defaults (the 'exit' field, the full horizon), without the spatial module, and with a
    # finite probe penalty Lambda: a probed path changes only if its detour D is below Lambda, so
    # Lambda is the price of the wait a re-route would save; points dearer than that go to the
    # temporal module instead (Section III of the paper, with Lambda no longer "large").
    ("model+CS-PIBT+STEAM(defaults)", SteamConfig.paper(**FIXED_BUFFERS)),
    ("model+CS-PIBT+STEAM(defaults)-spatial", SteamConfig.paper(**FIXED_BUFFERS, spatial=False)),
    *((f"model+CS-PIBT+STEAM(defaults)-L{lam:g}", SteamConfig.paper(**FIXED_BUFFERS, penalty=lam)) for lam in (16.0, 8.0, 4.0, 2.0)),
    # the size and form of the field's bump: the least penalty that still re-routes (phi = D + 1),
    # a quarter of the paper's D**2, and the 'enter' form
    ("model+CS-PIBT+STEAM(defaults)-linear", SteamConfig.paper(**FIXED_BUFFERS, phi="linear", tie_margin=1.0)),
    ("model+CS-PIBT+STEAM(defaults)-phi0.25", SteamConfig.paper(**FIXED_BUFFERS, phi_scale=0.25)),
    ("model+CS-PIBT+STEAM(defaults)-enter", SteamConfig.paper(**FIXED_BUFFERS, corrected_field="enter")),
    # a re-route is kept only if it pays in the prediction (SteamConfig.reroute_check), a predicted
    # point taken to cost c steps
    *((f"model+CS-PIBT+STEAM(defaults)+check-c{c:g}", SteamConfig.paper(**FIXED_BUFFERS, reroute_check=True, conflict_cost=c))
      for c in (1.0, 2.0, 4.0, 8.0, 16.0)),
]
# what STEAM did, per episode (its counters in the records)
MECHANISM = ("steam_spatial_points", "steam_reroutes", "steam_reroutes_rejected", "steam_delays")


def arms_for(shield: str) -> list:
    """ARMS, or without the shield the same arms aliased 'model...' instead of 'model+CS-PIBT...'."""
    return ARMS if shield == "cs-pibt" else [(a.replace("model+CS-PIBT", "model", 1), c) for a, c in ARMS]


def paired_table(records, all_arms=ARMS, ref_alias=None, prefix=None) -> str:
    """ISR of each arm minus the reference arm's (default: the first of ``all_arms``) on the same
    episode (same map, same key), mean ± 95% CI; ``prefix``: only the arms whose alias starts so."""
    ref_alias = ref_alias or all_arms[0][0]
    arms = [a for a, _ in all_arms if a != ref_alias and (prefix is None or a.startswith(prefix))]
    rows = []
    for n in sorted({r["env_grid_search"]["num_agents"] for r in records}):
        cell = [r for r in records if r["env_grid_search"]["num_agents"] == n]
        ref = [r for r in cell if r["algorithm"] == ref_alias]
        rows += [([n, alias], [([r for r in cell if r["algorithm"] == alias], ref)]) for alias in arms]
    return report.paired_table(["num_agents", "arm"], rows, [f"− {ref_alias} (paired)"], ("ISR",),
                               header=lambda p, k: f"{k} {p}", count_head="episodes")


def mechanism_table(records, all_arms=ARMS) -> str:
    """Per arm and agent count: what STEAM did per episode (mean ± 95% CI of its counters) and the
    mean detour D of a point a probe found avoidable (pooled over the arm's episodes). Records written
    before ``steam_reroutes_rejected`` existed come from arms without ``reroute_check``: 0."""
    order = {a[0]: i for i, a in enumerate(all_arms)}
    groups = {}
    for r in records:
        if "steam_spatial_points" in r["metrics"]:
            groups.setdefault((r["env_grid_search"]["num_agents"], r["algorithm"]), []).append(r["metrics"])
    rows = []
    for (n, alias), ms in sorted(groups.items(), key=lambda kv: (kv[0][0], order.get(kv[0][1], len(order)))):
        pts = sum(m["steam_spatial_points"] for m in ms)
        rows.append([n, alias, len(ms), *(report.format_value(k, evaluation.mean_ci([m.get(k, 0) for m in ms])) for k in MECHANISM),
                     f"{sum(m['steam_detour'] for m in ms) / pts:.2f}" if pts else "–"])
    return report.markdown_table(["num_agents", "arm", "episodes", *(f"{k} per episode" for k in MECHANISM),
                                  "mean detour D"], rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="mapf-gpt", choices=["mapf-gpt", "greedy"], help="'model' in the aliases")
    ap.add_argument("--checkpoint", default=None, help="MAPF-GPT msgpack (default: the package default)")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--set", default="mazes", choices=["mazes", "random", "warehouse"])
    ap.add_argument("--agents", default="48,64")
    ap.add_argument("--arms", default="all", help="comma-separated aliases, or 'all'")
    ap.add_argument("--action-mode", default="sample", choices=["sample", "argmax"])
    ap.add_argument("--out", default=None, help="default: results/shield_steam_ablation[_warehouse].json")
    ap.add_argument("--md", default=None, help="also write the table to this markdown file")
    ap.add_argument("--shield", default="cs-pibt", choices=["cs-pibt", "none"],
                    help="'none': the same arms without the shield (aliases 'model...' instead of 'model+CS-PIBT...')")
    args = ap.parse_args(argv)
    all_arms = arms_for(args.shield)
    ckpt = (args.checkpoint or default_checkpoint()) if args.policy == "mapf-gpt" else None
    arms = all_arms if args.arms == "all" else [a for a in all_arms if a[0] in args.arms.split(",")]
    unknown = set(args.arms.split(",")) - {a[0] for a in all_arms} if args.arms != "all" else set()
    if unknown or not arms or arms[0][0] != all_arms[0][0]:
        raise SystemExit(f"--arms: unknown {sorted(unknown)} or missing the reference arm {all_arms[0][0]!r}; "
                         f"choose from {[a[0] for a in all_arms]}")
    policy = ({"checkpoint": Path(ckpt).name, "sha256": resumable.file_digest(ckpt)} if ckpt else {"policy": args.policy})
    setting = {**policy, "episodes": args.episodes,
               "action_mode": args.action_mode, "set": args.set, **({"shield": "none"} if args.shield == "none" else {})}
    suffix = "" if args.set == "mazes" else f"_{args.set}"
    out = Path(args.out or RESULTS / f"shield_steam_ablation{suffix}.json")
    records = load_records(out, setting)
    done = {(r["env_grid_search"]["num_agents"], r["algorithm"]) for r in records}
    cfg = EnvConfig("soft", "nothing", 128, 5)
    for n in [int(x) for x in args.agents.split(",")]:
        for alias, steam_cfg in arms:
            if (n, alias) in done:
                continue
            arm = Arm(alias, args.policy, checkpoint=ckpt, steam=steam_cfg,
                      shield=None if args.shield == "none" else "cs-pibt", action_mode=args.action_mode)
            t0 = time.time()
            res = evaluation.evaluate(EvalPlan(cfg, cell_specs(args.set, n, args.episodes), (arm,), chunk_size=args.episodes),
                                      progress=False)
            records += res
            evaluation.write_json_atomic(str(out), {"setting": setting, "records": records})
            row = evaluation.summarize(res, keys=("CSR", "ISR"))[0]
            print(f"[{args.set}-{n}] {alias}: CSR {row['CSR'][0]:.3f} ISR {row['ISR'][0]:.3f} ({time.time() - t0:.0f} s)", flush=True)
    order = {a[0]: i for i, a in enumerate(all_arms)}
    rows = sorted(evaluation.summarize(records, keys=KEYS), key=lambda r: (r["num_agents"], order[r["algorithm"]]))
    who = (f"Checkpoint `{setting['checkpoint']}` (sha256 {setting['sha256'][:12]}…)" if ckpt else f"Policy {args.policy}")
    text = (f"{who}, {'CS-PIBT shield' if args.shield == 'cs-pibt' else 'no shield'}, benchmark {args.set}, "
            f"{args.episodes} episodes per cell, {'sampled' if args.action_mode == 'sample' else 'argmax'} actions; "
            "± = 95% CI over episodes.\n\n" + report.summary_table(rows, keys=KEYS)
            + "\n\n" + paired_table(records, all_arms))
    default = next((a for a, _ in all_arms if a.endswith("+STEAM(defaults)")), None)
    if any(r["algorithm"] == default for r in records):  # the re-route check against the paper's STEAM
        text += "\n\n" + paired_table(records, all_arms, default, prefix=default + "+check")
    text += "\n\n" + mechanism_table(records, all_arms)
    print("\n" + text)
    if args.md:
        Path(args.md).write_text(text + "\n")


if __name__ == "__main__":
    main()
