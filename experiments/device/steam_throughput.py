"""STEAM's throughput on one accelerator: greedy, greedy + STEAM, MAPF-GPT-2M and MAPF-GPT-2M + STEAM
in one run, each one jitted ``runner.batch_rollout`` of E episodes, with STEAM's cost as a ratio to the
bare policy measured in the same run. ``--tiny`` runs the same code at toy size on a CPU
(tests/experiments/test_steam_throughput_script.py).

Cells (generated maps: the device image has no pogema; soft collisions, ``--max-steps`` steps):

* ``random64``: 64 agents on 64x64 random maps of density 0.3 (``steam_speed.py``'s ``scaling64``),
  for greedy and greedy + STEAM;
* ``maze64``: 64 agents on 64x64 corridor mazes (``maps.maze_map``, density 0.3), for MAPF-GPT at the
  official 2M shape (random weights: a step costs the same whatever the weights) in ``--dtype``, alone
  and + STEAM.

STEAM runs at ``--setting``: ``defaults`` (``SteamConfig()``, what users run: 'auto' buffers and the
re-route check) or ``work`` (``_timing.STEAM_WORK``, the fixed-buffer work of the CPU speed tables
and of the roofline estimate).

Each arm: one call that compiles, then ``--repeats`` timed calls (the least wall time is kept).
Episodes run in batches of ``--chunk`` (default: all at once) so that a large E fits in memory.

On the accelerator machine::

    python experiments/device/steam_throughput.py --episodes 1024 --out $OUT/steam_throughput.json

It prints one markdown table and writes the same rows, with the device and the arguments, as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import _timing  # noqa: E402
from steam_speed import make_tasks  # noqa: E402  (generated maps: the device image has no pogema)

ARMS = ("greedy", "greedy + STEAM", "mapf-gpt-2M", "mapf-gpt-2M + STEAM")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--chunk", type=int, default=None, help="episodes per jitted call (default: all)")
    ap.add_argument("--agents", type=int, default=64)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--max-steps", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float32"], help="MAPF-GPT compute dtype")
    ap.add_argument("--model", default="2M", choices=["2M", "6M"])
    ap.add_argument("--setting", default="defaults", choices=_timing.SETTINGS,
                    help="STEAM's setting: SteamConfig() or the fixed-buffer work of the CPU tables (_timing.STEAM_WORK)")
    ap.add_argument("--arms", default=",".join(ARMS), help=f"comma-separated subset of {ARMS}")
    ap.add_argument("--out", help="JSON file for the rows")
    ap.add_argument("--tiny", action="store_true", help="toy size (2 episodes, 8 agents, 16x16, 16 steps, float32)")
    a = ap.parse_args(argv)
    if a.tiny:
        a.episodes, a.agents, a.size, a.max_steps, a.repeats, a.dtype = 2, 8, 16, 16, 1, "float32"
    a.arms = [x.strip() for x in a.arms.split(",") if x.strip()]
    bad = [x for x in a.arms if x not in ARMS]
    if bad or not a.arms:
        ap.error(f"unknown arms {bad}; choose from {ARMS}")
    for name in ("episodes", "chunk", "agents", "size", "max_steps", "repeats"):
        if getattr(a, name) is not None and getattr(a, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1")
    a.chunk = a.chunk or a.episodes
    if a.episodes % a.chunk:
        ap.error(f"--episodes {a.episodes} must be a multiple of --chunk {a.chunk}")
    return a


def make_arm(arm: str, a):
    import jax

    from steam_jax.policies.greedy import make_greedy_policy
    from steam_jax.policies.mapf_gpt.model import get_config, init_params
    from steam_jax.policies.mapf_gpt.policy import make_mapf_gpt_policy
    from steam_jax.steam import SteamConfig, wrap

    if arm.startswith("greedy"):
        inner, kind = make_greedy_policy(), "random"
    else:
        cfg = get_config(a.model)
        inner = make_mapf_gpt_policy(cfg, init_params(cfg, jax.random.PRNGKey(0)), dtype=a.dtype)
        kind = "maze"
    policy = wrap(inner, SteamConfig(episode_steps=a.max_steps, **_timing.steam_fields(a.setting))) if arm.endswith("STEAM") else inner
    return policy, kind


def run(a) -> list[dict]:
    import jax
    import numpy as np

    from steam_jax import runner
    from steam_jax.env import EnvConfig

    cfg = EnvConfig("soft", "nothing", a.max_steps, 5)
    task_sets = {}
    rows = []
    for arm in a.arms:
        policy, kind = make_arm(arm, a)
        if kind not in task_sets:
            task_sets[kind] = make_tasks(a.episodes, a.size, a.agents, kind)
        tb = task_sets[kind]
        keys = jax.random.split(jax.random.PRNGKey(0), a.episodes)
        fn = jax.jit(lambda p, t, k: runner.batch_rollout(cfg, policy, p, t, k).metrics)
        chunks = [(jax.tree.map(lambda x: x[i:i + a.chunk], tb), keys[i:i + a.chunk])
                  for i in range(0, a.episodes, a.chunk)]

        def call(fn=fn, policy=policy, chunks=chunks):
            return [fn(policy.params, t, k) for t, k in chunks]

        t0 = time.perf_counter()
        t = _timing.measure({arm: call}, repeats=a.repeats)[arm]
        csr = float(np.mean(np.concatenate([np.asarray(m["CSR"]) for m in call()])))
        steps = a.episodes * a.max_steps
        rows.append({"arm": arm, "maps": kind, "episodes": a.episodes, "compile_s": round(t.compile_s, 2),
                     "wall_s": round(t.wall_min, 4), "episodes_per_s": round(a.episodes / t.wall_min, 2),
                     "agent_steps_per_s": round(steps * a.agents / t.wall_min, 1), "CSR": round(csr, 4),
                     "arm_total_s": round(time.perf_counter() - t0, 1)})
        print(json.dumps(rows[-1]), flush=True)
    base = {"greedy + STEAM": "greedy", "mapf-gpt-2M + STEAM": "mapf-gpt-2M"}
    by_arm = {r["arm"]: r for r in rows}
    for r in rows:
        b = by_arm.get(base.get(r["arm"], r["arm"]))
        r["vs_bare_policy"] = round(r["wall_s"] / b["wall_s"], 3) if b else None
    return rows


def main(argv=None) -> int:
    a = parse_args(argv)
    import jax

    from steam_jax import report
    from steam_jax._io import atomic_write_json

    rows = run(a)
    device = f"{jax.devices()[0].device_kind} x{jax.device_count()} ({jax.default_backend()})"
    print(f"\n# steam_throughput; {device}; jax {jax.__version__}; {a.episodes} episodes x {a.agents} agents, "
          f"{a.size}x{a.size}, {a.max_steps} steps, chunk {a.chunk}, MAPF-GPT-{a.model} {a.dtype}")
    print(report.markdown_table(
        ["arm", "maps", "compile s", "wall s", "episodes/s", "agent-steps/s", "/ bare policy (wall)", "CSR"],
        ([r["arm"], r["maps"], r["compile_s"], r["wall_s"], r["episodes_per_s"], r["agent_steps_per_s"],
          "" if r["vs_bare_policy"] is None else f"{r['vs_bare_policy']:.2f}x", r["CSR"]] for r in rows)))
    if a.out:
        atomic_write_json(Path(a.out), {"device": device, "jax": jax.__version__, "args": vars(a), "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
