"""Why STEAM barely helps greedy argmax in the warehouse: classify where off-goal agents are stuck.

For every agent not on its goal at the end of an episode, take its greedy next cell on the static
field and classify it: 'head-on' (that cell holds an agent whose own next cell is ours), 'behind
parked' (it holds an agent parked on its goal), 'queued' (any other agent), 'free' (nobody there:
the agent is moving or oscillating). Also reports the share of predicted congestion points that are
imminent (h <= 2) at the last update.

Usage: python experiments/studies/steam_freeze_analysis.py [--cell wh-192] [--episodes 16]
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

from steam_jax import cost2go, env
from steam_jax.evaluation import stack_tasks, task_for_spec
from steam_jax.policies.greedy import make_greedy_policy
from steam_jax.steam import FIXED_BUFFERS, SteamConfig, wrap

from steam_ablation import cell_specs, run_variant  # noqa: E402 (same folder)


def classify(task_obst, pos, goals):
    fields = cost2go.distance_fields(task_obst, goals)
    a = np.asarray(cost2go.greedy_actions(fields, task_obst, pos))
    pos, goals = np.asarray(pos), np.asarray(goals)
    moves = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]])
    nxt = pos + moves[a]
    at = {tuple(p): i for i, p in enumerate(pos)}
    on_goal = np.all(pos == goals, axis=1)
    counts = {"head-on": 0, "behind parked": 0, "queued": 0, "free": 0}
    for i in np.nonzero(~on_goal)[0]:
        j = at.get(tuple(nxt[i]))
        if j is None or j == i:
            counts["free"] += 1
        elif on_goal[j]:
            counts["behind parked"] += 1
        elif tuple(nxt[j]) == tuple(pos[i]):
            counts["head-on"] += 1
        else:
            counts["queued"] += 1
    return counts, int((~on_goal).sum())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cell", default="wh-192")
    ap.add_argument("--episodes", type=int, default=16)
    args = ap.parse_args()
    env_cfg = env.EnvConfig(max_episode_steps=128)
    specs = cell_specs(args.cell, args.episodes)
    tlist = [task_for_spec(s, env_cfg) for s in specs]
    tasks = stack_tasks(tlist)
    greedy = make_greedy_policy()
    print(f"## {args.cell}, {args.episodes} episodes: end-state of off-goal agents (fraction of off-goal agents)")
    print("| variant | off-goal agents | head-on | behind parked | queued | free | points h<=2 at last update |")
    print("|---|---|---|---|---|---|---|")
    for name, pol in (("greedy", greedy), ("+STEAM", wrap(greedy, SteamConfig.paper(**FIXED_BUFFERS)))):
        out, _ = run_variant(env_cfg, pol, tasks)
        tot = {"head-on": 0, "behind parked": 0, "queued": 0, "free": 0}
        off = 0
        for e, t in enumerate(tlist):
            c, o = classify(t.obstacles, out.final_state.positions[e], t.goals[:, 0])
            off += o
            for k in tot:
                tot[k] += c[k]
        imminent = "-"
        if name != "greedy":
            d = jax.tree.map(np.asarray, out.policy_state.diag)
            v = d.points.valid
            imminent = f"{np.sum((d.points.h <= 2) & v) / max(np.sum(v), 1):.2f}"
        fr = {k: v / max(off, 1) for k, v in tot.items()}
        print(f"| {name} | {off / len(tlist):.1f} | {fr['head-on']:.2f} | {fr['behind parked']:.2f} | "
              f"{fr['queued']:.2f} | {fr['free']:.2f} | {imminent} |", flush=True)


if __name__ == "__main__":
    main()
