"""Are the expert's labels at DDG's failure states as consistent as at ordinary states?

DDG (``steam-jax finetune``) labels the states where MAPF-GPT fails with LaCAM's first plan from
there. LaCAM's plan depends on its seed (PIBT's tie-breaking, the candidate order). If the expert
picks a different first move for an agent under another seed more often at failure states than at
the start states the imitation data come from, the new samples teach a noisier target.

This script plays DDG rounds' collections (``collect.collect_round``'s maps, keys and failure
rule, ``DDGConfig`` defaults) with one MAPF-GPT checkpoint, then solves every failure state and every
episode's start state with ``--seeds`` expert seeds (``label_refine_iters`` 0, as DDG labels). Per
state: the share of seed pairs that give an agent the same first move, over the agents not on their
goal (the unit is the state; mean +- 95 % CI over states), and the failure states against the start
states of the same episodes, paired.

    python experiments/studies/ddg_label_agreement.py checkpoints/mapf-gpt-2l64-cpu.msgpack --rounds 1,2,3,4 --out agree.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import jax
import numpy as np

from steam_jax.evaluation import mean_ci
from steam_jax.policies.mapf_gpt.checkpoint import load_checkpoint
from steam_jax.train import data as data_lib
from steam_jax.train.ddg import collect
from steam_jax.train.ddg.rounds import DDGConfig


def first_moves(grid, state, goals, seeds, cfg: DDGConfig):
    """(S, N, 2) first move (row, col delta) of every agent in the expert's plan from ``state``, one
    row per seed; None where the expert finds no plan under some seed."""
    out = []
    for s in seeds:
        try:
            paths = data_lib.solve_instance(grid, state, goals, time_limit=cfg.time_limit, seed=int(s),
                                            pad_to=cfg.pad_to, refine_iters=cfg.label_refine_iters)
        except Exception as e:  # noqa: BLE001 - experts.NoSolutionError / InvalidPlanError: the state is skipped
            return None, f"{type(e).__name__}"
        out.append(paths[1] - paths[0] if len(paths) > 1 else np.zeros_like(paths[0]))
    return np.stack(out), "solved"


def agreement(moves, mask):
    """Mean over the agents in ``mask`` of the share of seed pairs with the same first move."""
    pairs = list(itertools.combinations(range(moves.shape[0]), 2))
    same = np.mean([np.all(moves[a] == moves[b], axis=-1) for a, b in pairs], axis=0)  # (N,)
    return float(np.mean(same[mask])) if mask.any() else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--rounds", default="1", help="the DDG rounds whose maps and keys are played (comma list)")
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--seeds", type=int, default=4, help="expert seeds per state (>= 2)")
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--out", default=None, help="JSON of the per-state rows")
    args = ap.parse_args(argv)
    try:
        rounds = [int(r) for r in args.rounds.split(",")]
    except ValueError:
        raise SystemExit(f"--rounds expects a comma list of ints, got {args.rounds!r}") from None
    if args.seeds < 2 or args.episodes < 1 or min(rounds) < 1:
        raise SystemExit("--seeds must be >= 2, --episodes and every round >= 1")
    cfg = DDGConfig(episodes_per_round=args.episodes, rollout_dtype=args.dtype)
    gpt_cfg, params = load_checkpoint(args.checkpoint)

    t0 = time.time()
    seeds = cfg.expert_seed + np.arange(args.seeds)
    rows = []
    for r in rounds:
        e0 = (r - 1) * cfg.episodes_per_round
        pairs = [(e0 + e, cfg.agents[e % len(cfg.agents)]) for e in range(cfg.episodes_per_round)]
        inst = collect.map_instances(cfg, cfg.map_seed_offset, pairs)
        base = jax.random.fold_in(jax.random.PRNGKey(cfg.rollout_seed), r)
        keys = [jax.random.fold_in(base, e) for e in range(len(pairs))]
        roll = collect._roll(cfg, gpt_cfg, params, inst, keys, record=True, chunk=cfg.rollout_chunk, dtype=args.dtype)
        fails = collect.gap_failures(cfg, inst, roll)
        print(f"round {r}: rollouts and failure rule at {time.time() - t0:.0f} s; "
              f"{sum(f['kind'] != 'none' for f in fails)} of {len(fails)} episodes degraded", flush=True)
        for i, ((name, grid, starts, goals), f) in enumerate(zip(inst, fails)):
            states = [("start", 0, np.asarray(starts))]
            if f["kind"] != "none":
                states.append(("failure", int(f["t"]), np.asarray(roll["positions"][i][f["t"]])))
            for kind, t, state in states:
                moves, status = first_moves(grid, state, goals, seeds, cfg)
                row = {"round": r, "episode": i, "map": name, "agents": int(len(goals)), "state": kind, "t": t,
                       "expert": status}
                if moves is not None:
                    off_goal = np.any(state != goals, axis=-1)
                    row["off_goal"] = int(off_goal.sum())
                    row["agree"] = agreement(moves, off_goal)
                    row["wait_share"] = float(np.mean(np.all(moves == 0, axis=-1)[:, off_goal])) if off_goal.any() else float("nan")
                rows.append(row)

    print(f"\n{args.checkpoint}, rounds {args.rounds}, {args.episodes} episodes each, {args.seeds} expert seeds "
          f"({time.time() - t0:.0f} s)\n")
    print("| states | n | first-move agreement (agents off goal) | expert waits (agents off goal) |")
    print("|---|---|---|---|")
    starts = {(x["round"], x["episode"]): x["agree"] for x in rows if x["state"] == "start" and "agree" in x}
    groups = {"start": lambda x: x["state"] == "start",
              "failure": lambda x: x["state"] == "failure",
              "failure, t > 0": lambda x: x["state"] == "failure" and x["t"] > 0}  # t = 0 is the start state
    for label, keep in groups.items():
        got = [x for x in rows if keep(x) and "agree" in x]
        if got:
            cells = [mean_ci([x[k] for x in got if np.isfinite(x[k])]) for k in ("agree", "wait_share")]
            print(f"| {label} | {len(got)} | " + " | ".join(f"{m:.3f} ± {h:.3f}" for m, h in cells) + " |")
    print()
    for label in ("failure", "failure, t > 0"):
        paired = [x["agree"] - starts[(x["round"], x["episode"])] for x in rows
                  if groups[label](x) and "agree" in x and (x["round"], x["episode"]) in starts]
        if paired:
            m, h = mean_ci(paired)
            print(f"{label} - start of the same episode, paired ({len(paired)}): {m:+.3f} ± {h:.3f}")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"checkpoint": args.checkpoint, "rounds": rounds, "seeds": seeds.tolist(),
                       "config": {"episodes": args.episodes, "dtype": args.dtype}, "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
