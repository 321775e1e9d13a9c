"""Closed-loop cost per agent-step of each policy on the same episodes: PRIMAL2 next to MAPF-GPT.

    python experiments/bench/policy_step.py [--episodes 4] [--agents 32] [--steps 32] [--repeats 5]

One jitted ``runner.batch_rollout`` (observation / tokenizer + network + env step, the whole loop)
per arm, on the protocol's dense PRIMAL2 mazes (``maps.primal2_maze_map``, w = 40, 43x43, map seeds
1000 + e, task seed e), ``finish``, soft collisions, argmax. Arms: ``greedy`` (no network), the
shipped ``mapf-gpt`` (the package default, ``steam_jax.policies.mapf_gpt.default_checkpoint()``,
printed in the header), MAPF-GPT-2M's shape with random weights (the official model's cost; weights
do not change the time; ``mapf-gpt-2l64-random`` likewise for the 2-layer 64-wide shape), the
shipped ``primal2``; each network arm in float32 and bfloat16. ``_timing.measure`` times the arms:
first call apart, then ``--repeats`` interleaved rounds, medians. Prints one JSON line per arm: ms
per agent-step (wall and process CPU, XLA's threads included), and the ratio to the shipped MAPF-GPT
in float32 measured in the same run (the baseline).
"""

from __future__ import annotations

import argparse
import json
import os

import _timing


# network shapes timed with random weights (weights do not change the time): the official 2M, and the
# 2-layer 64-wide shape of the default checkpoint
RANDOM_SHAPES = {"mapf-gpt-2M-random": "2M", "mapf-gpt-2l64-random": {"n_layer": 2, "n_head": 2, "n_embd": 64}}


def _arms(names, dtypes):
    import jax

    from steam_jax.policies import mapf_gpt
    from steam_jax.policies.registry import make_policy

    for name in names:
        if name == "greedy":
            yield name, None, make_policy("greedy")
            continue
        for dt in dtypes:
            if name in RANDOM_SHAPES:
                cfg = mapf_gpt.get_config(RANDOM_SHAPES[name])
                pol = mapf_gpt.make_mapf_gpt_policy(cfg, mapf_gpt.init_params(cfg, jax.random.PRNGKey(0)), dtype=dt)
            else:
                pol = make_policy(name, dtype=dt)
            yield name, dt, pol


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--agents", type=int, default=32)
    ap.add_argument("--steps", type=int, default=32, help="env steps per timed call (the episode limit)")
    ap.add_argument("--repeats", type=int, default=5, help="timed rounds (each runs every arm once)")
    ap.add_argument("--policies", default="greedy,mapf-gpt,mapf-gpt-2M-random,primal2")
    ap.add_argument("--dtypes", default="float32,bfloat16")
    args = ap.parse_args()
    for k in ("episodes", "agents", "steps", "repeats"):
        if getattr(args, k) < 1:
            ap.error(f"--{k} must be >= 1, got {getattr(args, k)}")
    names = args.policies.split(",")
    known = ("greedy", "mapf-gpt", *RANDOM_SHAPES, "primal2")
    if bad := [n for n in names if n not in known]:
        ap.error(f"unknown --policies {bad}; choose from {known}")
    dtypes = args.dtypes.split(",")
    if bad := [d for d in dtypes if d not in ("float32", "bfloat16")]:
        ap.error(f"unknown --dtypes {bad}; choose from float32,bfloat16")

    import jax

    from steam_jax import maps, runner, tasks
    from steam_jax.env import EnvConfig
    from steam_jax.policies.mapf_gpt import default_checkpoint

    print(_timing.provenance("policy_step", f"mapf-gpt = {os.path.basename(default_checkpoint())}, "
                             f"{args.episodes} episodes x {args.agents} agents x {args.steps} steps, "
                             f"{args.repeats} rounds"), flush=True)
    ts = [tasks.sample_task(jax.random.PRNGKey(e), maps.parse_map(maps.primal2_maze_map(1000 + e, 40)), args.agents)
          for e in range(args.episodes)]
    batch = tasks.batch_tasks(ts)
    keys = jax.random.split(jax.random.PRNGKey(0), args.episodes)
    cfg = EnvConfig(max_episode_steps=args.steps, on_target="finish")
    fns = {}
    for name, dt, pol in _arms(names, dtypes):
        fn = runner.make_batch_rollout_fn(cfg, pol)
        fns[(name, dt)] = lambda fn=fn, pol=pol: fn(pol.params, batch, keys).metrics
    t = _timing.measure(fns, args.repeats)
    n = args.episodes * args.agents * args.steps
    base = t[("mapf-gpt", "float32")].wall if ("mapf-gpt", "float32") in t else None
    for (name, dt), x in t.items():
        print(json.dumps({
            "policy": name, "dtype": dt, "episodes": args.episodes, "agents": args.agents,
            "steps": args.steps, "rounds": args.repeats, "compile_s": round(x.compile_s, 1),
            "ms_per_agent_step": round(1e3 * x.wall / n, 4), "cpu_ms_per_agent_step": round(1e3 * x.cpu / n, 4),
            "vs_mapf_gpt_f32": None if base is None else round(x.wall / base, 3)}), flush=True)


if __name__ == "__main__":
    main()
