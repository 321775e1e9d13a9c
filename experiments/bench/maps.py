"""Host-side cost of map/task construction, against baselines measured in the same run.

1. Regenerating the benchmark map sets: steam_jax.maps (numpy reimplementation, cache cleared) vs
   pogema-toolbox 0.1.1's own generators (run in a subprocess, timed inside it).
2. Building one task: steam_jax parse_map + tasks.sample_task vs pogema's ``Grid(GridConfig(map=...,
   num_agents, seed))`` (obstacles + start/goal generation, what every pogema reset pays).

    python experiments/bench/maps.py [--repeats 5]

Prints medians of interleaved rounds (``_timing.measure``); ratio > 1 means steam_jax is faster.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys

import jax

import _timing
from steam_jax import maps, tasks

# pogema-toolbox's generators are timed in a subprocess of this interpreter (the `[toolbox]` extra).
HAS_TOOLBOX = importlib.util.find_spec("pogema_toolbox") is not None

_TB_SCRIPT = """
import json, time
from pogema_toolbox.generators.random_generator import MapRangeSettings, generate_map
from pogema_toolbox.generators.maze_generator import MazeRangeSettings, MazeGenerator
out = {}
for name in ("random", "mazes"):
    ts = []
    for _ in range(%(repeats)d):
        t = time.perf_counter()
        if name == "random":
            m = [generate_map(MapRangeSettings().sample(s)) for s in range(128)]
        else:
            r = MazeRangeSettings(width_min=17, width_max=21, height_min=17, height_max=21)
            m = [MazeGenerator.generate_maze(**r.sample(s)) for s in range(128)]
        ts.append(time.perf_counter() - t)
    out[name] = sorted(ts)[len(ts) // 2]
print(json.dumps(out))
"""


def bench_benchmark_maps(repeats):
    print("== benchmark map sets (128 maps each), median seconds per set")
    ref = None
    if HAS_TOOLBOX:
        res = subprocess.run([sys.executable, "-c", _TB_SCRIPT % {"repeats": repeats}], capture_output=True,
                             text=True, check=True)
        ref = json.loads(res.stdout)
    for name in ("random", "mazes"):
        def ours():
            maps._benchmark_items.cache_clear()
            maps.benchmark_maps(name)

        t = _timing.measure({"ours": ours}, repeats)["ours"].wall
        line = f"{name:8s} steam_jax {t * 1e3:8.1f} ms"
        if ref:
            line += f" | pogema-toolbox {ref[name] * 1e3:8.1f} ms | ratio {ref[name] / t:5.2f}x"
        print(line)
    t_cached = _timing.measure({"cached": lambda: maps.benchmark_maps("random")}, repeats)["cached"].wall
    print(f"cached benchmark_maps('random'): {t_cached * 1e6:.0f} us (dict copy)")


def bench_tasks(repeats):
    from pogema import GridConfig
    from pogema.grid import Grid

    print("== one task: median ms per task over 20 seeds/keys")
    cases = [
        ("random 20x20 d~0.2", maps.benchmark_maps("random")["validation-random-seed-000"], 64),
        ("maze 21x21", maps.benchmark_maps("mazes")["validation-mazes-seed-000"], 64),
        ("warehouse 33x46", maps.warehouse_map(), 192),
        ("random 64x64 d=0.3", maps.random_map(0, 64, 64, 0.3), 256),
    ]
    keys = [jax.random.key(i) for i in range(20)]
    tasks.sample_task(keys[0], maps.parse_map(cases[0][1]), 2)  # compile the key split/bits once
    for label, text, n in cases:
        def ours():
            for k in keys:
                tasks.sample_task(k, maps.parse_map(text), n)

        def pogema():
            for s in range(20):
                Grid(GridConfig(map=text, num_agents=n, seed=s, obs_radius=5))

        t = _timing.measure({"ours": ours, "pogema": pogema}, repeats)
        t_ours, t_pog = t["ours"].wall / len(keys), t["pogema"].wall / len(keys)
        print(f"{label:20s} N={n:3d} steam_jax {t_ours * 1e3:7.2f} ms | pogema Grid {t_pog * 1e3:7.2f} ms | "
              f"ratio {t_pog / t_ours:5.2f}x")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(_timing.provenance("maps", f"{args.repeats} rounds"))
    bench_benchmark_maps(args.repeats)
    bench_tasks(args.repeats)


if __name__ == "__main__":
    main()
