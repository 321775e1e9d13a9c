"""How consistent are the expert's labels? The same state under several expert seeds.

The imitation targets (MAPF-GPT's data and DDG's failure labels, PRIMAL2's data) are one LaCAM
plan per state, and the plan depends on the expert's seed (PIBT's tie-breaking, the candidate
order, LNS). Per state: the share of seed pairs that give an agent the same first move, over the
agents not on their goal (the unit is the state; mean +- 95 % CI over states). Where another seed
moves an agent otherwise, no policy imitating one seed's plans can match both.

``ddg CHECKPOINT``: DDG rounds' collections (``collect.collect_round``'s maps, keys and failure
rule, ``DDGConfig`` defaults) played by one MAPF-GPT checkpoint; every failure state and every
episode's start state, solved as DDG labels (``label_refine_iters`` 0); failure against start
states of the same episodes, paired. Is a DDG label noisier than a base-data one?

``primal2``: the start states of PRIMAL2's dense 40x40 mazes (``primal2_protocol.cell_specs``), solved
as PRIMAL2's imitation data are (``primal2_data.solve_episode``: LaCAM + LNS, ``Primal2DataConfig``
defaults).

    python experiments/studies/expert_label_agreement.py ddg checkpoints/mapf-gpt-2l64-cpu.msgpack --rounds 1,2,3,4
    python experiments/studies/expert_label_agreement.py primal2 --agents 32:32,64:16 --first-seed 500000
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from steam_jax.evaluation import mean_ci
from steam_jax.experts import InvalidPlanError, NoSolutionError
from steam_jax.train import data as data_lib
from steam_jax.train.ddg.rounds import DDGConfig
from steam_jax.types import MOVES_NP

HERE = Path(__file__).resolve().parent


def first_moves(solve, seeds):
    """(S, N, 2) first move (row, col delta) of every agent under each expert seed, ``solve(seed)``
    -> (N, 2); (None, why) where the expert finds no valid plan under some seed."""
    try:
        return np.stack([solve(int(s)) for s in seeds]), "solved"
    except (NoSolutionError, InvalidPlanError) as e:  # counted in the rows, not dropped
        return None, type(e).__name__


def ddg_first_move(grid, state, goals, cfg: DDGConfig):
    """``solve`` for :func:`first_moves` as DDG labels: LaCAM from ``state`` (``label_refine_iters``)."""
    def solve(seed):
        paths = data_lib.solve_instance(grid, state, goals, time_limit=cfg.time_limit, seed=seed, pad_to=cfg.pad_to,
                                        refine_iters=cfg.label_refine_iters)
        return paths[1] - paths[0] if len(paths) > 1 else np.zeros_like(paths[0])
    return solve


def primal2_first_move(cfg, obstacles, starts, goals):
    """``solve`` for :func:`first_moves` as PRIMAL2's data label: ``primal2_data.solve_episode``."""
    from steam_jax.train import primal2_data as pd

    def solve(seed):
        actions, _ = pd.solve_episode(dataclasses.replace(cfg, expert_seed=seed), obstacles, starts, goals)
        return MOVES_NP[actions[0]]
    return solve


def agreement(moves, mask):
    """Mean over the agents in ``mask`` of the share of seed pairs with the same first move."""
    pairs = list(itertools.combinations(range(moves.shape[0]), 2))
    same = np.mean([np.all(moves[a] == moves[b], axis=-1) for a, b in pairs], axis=0)  # (N,)
    return float(np.mean(same[mask])) if mask.any() else float("nan")


def _row_stats(row, moves, state, goals):
    off_goal = np.any(state != goals, axis=-1)
    row["off_goal"] = int(off_goal.sum())
    row["agree"] = agreement(moves, off_goal)
    row["wait_share"] = float(np.mean(np.all(moves == 0, axis=-1)[:, off_goal])) if off_goal.any() else float("nan")
    return row


def _table(rows, groups):
    print("| states | n | first-move agreement (agents off goal) | expert waits (agents off goal) |")
    print("|---|---|---|---|")
    for label, keep in groups.items():
        got = [x for x in rows if keep(x) and "agree" in x]
        if got:
            cells = [mean_ci([x[k] for x in got if np.isfinite(x[k])]) for k in ("agree", "wait_share")]
            print(f"| {label} | {len(got)} | " + " | ".join(f"{m:.3f} ± {h:.3f}" for m, h in cells) + " |")
    unsolved = [x for x in rows if "agree" not in x]
    if unsolved:
        print(f"\n{len(unsolved)} states without a plan under every seed: " + ", ".join(sorted({x["expert"] for x in unsolved})))


def run_ddg(args) -> dict:
    from steam_jax.policies.mapf_gpt.checkpoint import load_checkpoint
    from steam_jax.train.ddg import collect

    try:
        rounds = [int(r) for r in args.rounds.split(",")]
    except ValueError:
        raise SystemExit(f"--rounds expects a comma list of ints, got {args.rounds!r}") from None
    if args.episodes < 1 or min(rounds) < 1:
        raise SystemExit("--episodes and every round must be >= 1")
    cfg = DDGConfig(episodes_per_round=args.episodes, rollout_dtype=args.dtype)
    seeds = cfg.expert_seed + np.arange(args.seeds)
    gpt_cfg, params = load_checkpoint(args.checkpoint)
    t0 = time.time()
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
                moves, status = first_moves(ddg_first_move(grid, state, goals, cfg), seeds)
                row = {"round": r, "episode": i, "map": name, "agents": int(len(goals)), "state": kind, "t": t,
                       "expert": status}
                rows.append(row if moves is None else _row_stats(row, moves, state, goals))

    print(f"\n{args.checkpoint}, rounds {args.rounds}, {args.episodes} episodes each, {len(seeds)} expert seeds "
          f"({time.time() - t0:.0f} s)\n")
    groups = {"start": lambda x: x["state"] == "start",
              "failure": lambda x: x["state"] == "failure",
              "failure, t > 0": lambda x: x["state"] == "failure" and x["t"] > 0}  # t = 0 is the start state
    _table(rows, groups)
    print()
    starts = {(x["round"], x["episode"]): x["agree"] for x in rows if x["state"] == "start" and "agree" in x}
    for label in ("failure", "failure, t > 0"):
        paired = [x["agree"] - starts[(x["round"], x["episode"])] for x in rows
                  if groups[label](x) and "agree" in x and (x["round"], x["episode"]) in starts]
        if paired:
            m, h = mean_ci(paired)
            print(f"{label} - start of the same episode, paired ({len(paired)}): {m:+.3f} ± {h:.3f}")
    return {"seeds": seeds.tolist(), "checkpoint": args.checkpoint, "rounds": rounds,
            "config": {"episodes": args.episodes, "dtype": args.dtype}, "rows": rows}


def run_primal2(args) -> dict:
    sys.path.insert(0, str(HERE.parent / "paper"))
    import primal2_protocol as P

    from steam_jax import env, evaluation
    from steam_jax.train.primal2_data import Primal2DataConfig

    cells = P.parse_agent_cells(args.agents)
    cfg, env_cfg = Primal2DataConfig(), env.EnvConfig("soft", "finish", P.MAX_STEPS)
    seeds = cfg.expert_seed + np.arange(args.seeds)
    t0 = time.time()
    rows = []
    for n, episodes in cells:
        for spec in P.cell_specs("dense_mazes", n, episodes, first_seed=args.first_seed):
            t = evaluation.task_for_spec(spec, env_cfg)
            obst, starts, goals = np.asarray(t.obstacles), np.asarray(t.starts), np.asarray(t.goals[:, 0])
            moves, status = first_moves(primal2_first_move(cfg, obst, starts, goals), seeds)
            row = {"map": spec.map_name, "agents": n, "state": "start", "expert": status}
            rows.append(row if moves is None else _row_stats(row, moves, starts, goals))
    print(f"\nPRIMAL2 dense mazes from seed {args.first_seed}, {args.agents}, {len(seeds)} expert seeds "
          f"({time.time() - t0:.0f} s)\n")
    _table(rows, {f"start, {n} agents": (lambda x, n=n: x["agents"] == n) for n, _ in cells})
    return {"seeds": seeds.tolist(), "agents": args.agents, "first_seed": args.first_seed, "rows": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--seeds", type=int, default=4, help="expert seeds per state (>= 2)")
    common.add_argument("--out", default=None, help="JSON of the per-state rows")
    sub = ap.add_subparsers(dest="mode", required=True)
    d = sub.add_parser("ddg", parents=[common], help="DDG's failure and start states, played by a MAPF-GPT checkpoint")
    d.add_argument("checkpoint")
    d.add_argument("--rounds", default="1", help="the DDG rounds whose maps and keys are played (comma list)")
    d.add_argument("--episodes", type=int, default=32, help="episodes per round")
    d.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    p = sub.add_parser("primal2", parents=[common], help="start states of PRIMAL2's dense mazes, labelled as its data")
    p.add_argument("--agents", default="32:32,64:16", help="N:EPISODES[,N:EPISODES...]")
    p.add_argument("--first-seed", type=int, default=500_000, help="maze e has map seed first_seed + e")
    args = ap.parse_args(argv)
    if args.seeds < 2:
        raise SystemExit("--seeds must be >= 2")
    out = (run_ddg if args.mode == "ddg" else run_primal2)(args)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"mode": args.mode, **out}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
