"""Compile time and run time of whole evaluation programs under XLA:CPU flag sets, with ratios
against XLA's defaults measured in the same run.

    python experiments/bench/xla_flags.py                     # 256 episodes, 20x20, 64 agents
    python experiments/bench/xla_flags.py --episodes 16 --size 10 --agents 8 --steps 16 --rounds 1   # tiny

Programs (each one jit of a batched rollout, sampled actions, 128 steps by default): greedy,
greedy + STEAM, greedy + STEAM + CS-PIBT, and a 2-layer 64-wide MAPF-GPT (random weights: speed only).
Each flag set runs in its own subprocess (XLA_FLAGS is read when the backend starts); the driver
repeats the grid ``--rounds`` times, interleaved, and reports medians over rounds. Compile time is
``lower().compile()``; run time the median of ``--repeats`` calls after one warm-up, each ended by
``block_until_ready``. Every flag set's outputs are hashed: the table says whether they equal the
default's bit for bit.

Flag sets: ``default``; ``classic`` = ``--xla_cpu_use_fusion_emitters=false`` (XLA:CPU's classic
fusion emitters instead of the MLIR ones); ``classic-O1`` = classic + ``--xla_backend_optimization_level=1
--xla_llvm_disable_expensive_passes=true`` (the test suite's setting, tests/conftest.py).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import _timing

FLAG_SETS = {
    "default": "",
    "classic": "--xla_cpu_use_fusion_emitters=false",
    "classic-O1": "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=1 "
                  "--xla_llvm_disable_expensive_passes=true",
}
PROGRAMS = ("greedy", "greedy+STEAM", "greedy+STEAM+CS-PIBT", "mapf-gpt-2l64")


def worker(a) -> dict:
    import hashlib

    import jax
    import numpy as np

    from steam_jax import env, maps, runner, steam, tasks
    from steam_jax.policies import registry
    from steam_jax.policies.mapf_gpt import GPTConfig, init_params, make_mapf_gpt_policy
    from steam_jax.shields import make_cs_pibt

    cfg = env.EnvConfig(max_episode_steps=a.steps)
    grids = [maps.parse_map(maps.random_map(i, a.size, a.size, 0.3)).obstacles for i in range(a.episodes)]
    batch = tasks.batch_tasks([tasks.sample_task(jax.random.PRNGKey(i), g, a.agents) for i, g in enumerate(grids)])
    keys = jax.random.split(jax.random.PRNGKey(0), a.episodes)
    greedy = registry.make_policy("greedy")
    gcfg = GPTConfig(n_layer=2, n_head=2, n_embd=64)
    with_steam = steam.wrap(greedy, steam.SteamConfig(episode_steps=a.steps, **_timing.STEAM_WORK))
    arms = {
        "greedy": (greedy, ()),
        "greedy+STEAM": (with_steam, ()),
        "greedy+STEAM+CS-PIBT": (with_steam, (make_cs_pibt("soft"),)),
        "mapf-gpt-2l64": (make_mapf_gpt_policy(gcfg, init_params(gcfg, jax.random.PRNGKey(0))), ()),
    }
    out = {}
    for name in a.programs:
        pol, filt = arms[name]
        fn = jax.jit(lambda t, k, pol=pol, filt=filt: runner.batch_rollout(
            cfg, pol, pol.params, t, k, filters=filt, action_mode="sample").metrics)
        t0 = time.perf_counter()
        comp = fn.lower(batch, keys).compile()
        compile_s = time.perf_counter() - t0
        res = jax.block_until_ready(comp(batch, keys))
        run_s = _timing.measure({"run": lambda: comp(batch, keys)}, a.repeats)["run"].wall
        digest = hashlib.sha256(b"".join(np.asarray(res[k]).tobytes() for k in sorted(res)
                                         if not k.startswith("runtime"))).hexdigest()[:16]
        out[name] = {"compile_s": compile_s, "run_s": run_s, "digest": digest}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--size", type=int, default=20)
    ap.add_argument("--agents", type=int, default=64)
    ap.add_argument("--steps", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--flags", nargs="+", default=list(FLAG_SETS), choices=list(FLAG_SETS))
    ap.add_argument("--programs", nargs="+", default=list(PROGRAMS), choices=list(PROGRAMS))
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    for name in ("episodes", "size", "agents", "steps", "rounds", "repeats"):
        if getattr(a, name) < 1:
            ap.error(f"--{name} must be >= 1")
    if a.agents > a.size * a.size // 2:
        ap.error(f"--agents {a.agents} does not fit a {a.size}x{a.size} map at density 0.3")
    if "default" not in a.flags:
        ap.error("--flags must include 'default' (the baseline of every ratio)")
    if a.worker:
        print(json.dumps(worker(a)))
        return 0

    print(_timing.provenance("xla_flags", f"{a.episodes} episodes, {a.size}x{a.size} d=0.3, {a.agents} agents, "
                             f"{a.steps} steps, {a.rounds} rounds x {a.repeats} repeats"), flush=True)
    args = [sys.executable, __file__, "--worker"] + [f"--{k}={getattr(a, k)}" for k in
                                                     ("episodes", "size", "agents", "steps", "repeats")]
    args += ["--programs", *a.programs]
    rows = {f: [] for f in a.flags}
    base_env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    for r in range(a.rounds):
        for f in a.flags:
            env = dict(base_env, XLA_FLAGS=FLAG_SETS[f]) if FLAG_SETS[f] else base_env
            p = subprocess.run(args, capture_output=True, text=True, env=env)
            if p.returncode != 0:
                raise SystemExit(f"worker for flag set {f!r} failed:\n{p.stderr[-3000:]}")
            rows[f].append(json.loads(p.stdout.strip().splitlines()[-1]))
            print(f"  round {r + 1} {f}: done", flush=True)

    med = lambda f, prog, k: statistics.median(x[prog][k] for x in rows[f])  # noqa: E731
    print("\n| program | flags | compile s | run s | compile / default | run / default | same results |")
    print("|---|---|---|---|---|---|---|")
    for prog in a.programs:
        c0, r0, d0 = med("default", prog, "compile_s"), med("default", prog, "run_s"), rows["default"][0][prog]["digest"]
        for f in a.flags:
            c, rr = med(f, prog, "compile_s"), med(f, prog, "run_s")
            same = all(x[prog]["digest"] == d0 for x in rows[f])
            print(f"| {prog} | {f} | {c:.2f} | {rr:.3f} | {c / c0:.2f} | {rr / r0:.2f} | {'yes' if same else 'NO'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
