"""The open question of studies/steam_vs_cs_pibt.md: does the 'exit' form of STEAM's corrected field
stop spatial re-routing from costing a MAPF-GPT checkpoint ISR on top of CS-PIBT?

Arms (all with the CS-PIBT shield, sampled actions, STEAM otherwise at the paper's defaults):
model+CS-PIBT; +STEAM with the old corrected field ('enter', H = 16); +STEAM 'exit' (H = 16);
+STEAM 'exit' with the full horizon (the new defaults); +STEAM 'exit' with Lambda = 4. Same episodes (the first E benchmark mazes,
seed 0) and per-episode keys in every arm, so the ISR differences are paired. Episodes run in
chunks of ``--chunk`` and every finished chunk is kept in ``--out``: an interrupted run resumes.

    python experiments/studies/steam_gpt_field.py --episodes 8 --agents 48 --arms shield,enter
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "eval"))

from model_card_eval import cell_specs  # noqa: E402

from steam_jax import evaluation, report  # noqa: E402
from steam_jax.env import EnvConfig  # noqa: E402
from steam_jax.eval_plan import Arm  # noqa: E402
from steam_jax.policies.mapf_gpt.checkpoint import default_checkpoint  # noqa: E402
from steam_jax.steam import FIXED_BUFFERS, SteamConfig  # noqa: E402

OLD = SteamConfig.paper(**FIXED_BUFFERS, horizon=16, corrected_field="enter")
ARMS = {
    "shield": ("model+CS-PIBT", None),
    "enter": ("model+CS-PIBT+STEAM[enter,H16]", OLD),
    "exit": ("model+CS-PIBT+STEAM[exit,H16]", dataclasses.replace(OLD, corrected_field="exit")),
    "exit-full": ("model+CS-PIBT+STEAM[exit,full]", dataclasses.replace(OLD, corrected_field="exit", horizon="full")),
    # Lambda = 4: a detour longer than 4 moves no longer counts as avoidable (the point goes temporal)
    "exit-lam4": ("model+CS-PIBT+STEAM[exit,H16,Lambda4]", dataclasses.replace(OLD, corrected_field="exit", penalty=4.0)),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--agents", type=int, default=48)
    ap.add_argument("--arms", default="shield,enter,exit")
    ap.add_argument("--chunk", type=int, default=2)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "steam_gpt_field.json"))
    args = ap.parse_args(argv)
    arms = args.arms.split(",")
    if any(a not in ARMS for a in arms):
        raise SystemExit(f"--arms: choose from {list(ARMS)}")
    out = Path(args.out)
    store = json.loads(out.read_text()) if out.exists() else {}
    ckpt = default_checkpoint()
    cfg = EnvConfig("soft", "nothing", 128, 5)
    specs = cell_specs("mazes", args.agents, args.episodes)
    for a in arms:
        alias, steam_cfg = ARMS[a]
        key = f"{args.agents}/{args.episodes}/{alias}"
        done = {(0, int(k)): r for k, r in store.get(key, {}).items()}
        if len(done) == len(specs):
            continue
        arm = evaluation.build_arm(Arm(alias, "mapf-gpt", checkpoint=ckpt, steam=steam_cfg, shield="cs-pibt"), cfg)

        def save(new, key=key):
            store.setdefault(key, {}).update({str(k): r for (_, k), r in new.items()})
            tmp = str(out) + ".tmp"
            Path(tmp).write_text(json.dumps(store))
            os.replace(tmp, out)

        t0 = time.time()
        evaluation.evaluate_policy(cfg, arm.policy, arm.params, specs, algorithm=alias, chunk_size=args.chunk,
                                   filters=arm.filters, action_mode="sample", progress=False, done=done, on_chunk=save)
        print(f"{alias}: {time.time() - t0:.0f} s", flush=True)
    ref = store.get(f"{args.agents}/{args.episodes}/{ARMS['shield'][0]}", {})
    print(f"\nmazes, {args.agents} agents, {args.episodes} episodes, sampled, CS-PIBT in every arm; ± = 95% CI")
    print("| arm | episodes | ISR | ISR − model+CS-PIBT (paired) | SoC |")
    print("|---|---|---|---|---|")
    for a, (alias, _) in ARMS.items():
        recs = store.get(f"{args.agents}/{args.episodes}/{alias}", {})
        ks = sorted(recs, key=int)
        if not ks:
            continue
        isr = np.array([recs[k]["metrics"]["ISR"] for k in ks])
        soc = np.array([recs[k]["metrics"]["SoC"] for k in ks])
        both = [k for k in ks if k in ref]
        d = np.array([recs[k]["metrics"]["ISR"] - ref[k]["metrics"]["ISR"] for k in both])
        m, c = evaluation.mean_ci(isr)
        dm, dc = evaluation.mean_ci(d) if len(d) else (float("nan"), float("nan"))
        sm, sc = evaluation.mean_ci(soc)
        print(f"| {alias} | {len(ks)} | {report.format_mean_ci((m, c))} | {report.format_diff((dm, dc))} | "
              f"{report.format_mean_ci((sm, sc), 0)} |")


if __name__ == "__main__":
    main()
