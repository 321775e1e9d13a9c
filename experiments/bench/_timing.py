"""The one timing helper of experiments/bench: compile once, then interleaved repeats; and the
provenance line every benchmark prints first.

    import _timing
    print(_timing.provenance("env_step", "256 tasks 64x64, 64 agents"))
    t = _timing.measure({"new": lambda: f(x), "old": lambda: g(x)}, repeats=5)
    print(t["new"].wall, t["old"].wall / t["new"].wall)   # median wall s; ratio against the baseline

``profile_parts`` runs a function under XLA's profiler and sums its thunks' time by part (the
bench scripts that attribute a compiled program's kernels: ``mapf_gpt_profile``, ``steam_speed
--trace``).

Every call of a measured function ends in ``jax.block_until_ready`` on what it returns. The first
call of each function (trace, compile and one run) is timed apart as ``compile_s``; then each of
``repeats`` rounds calls every function once, in order, so a change in the machine's speed during
the run hits every variant alike and ratios measured in one run stay meaningful. Each call records
wall time and this process's CPU time (all of XLA's threads): CPU time is the steadier number on a
shared machine, wall time the one a user waits for.

Bench scripts import this module by name (``import _timing``): Python puts the script's own folder
first on ``sys.path``. jax is imported only when a function is measured, so a script may set
``XLA_FLAGS`` after importing this module and before jax starts.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field

# the extensions XLA:CPU's dot kernels pick between, in /proc/cpuinfo's spelling: bf16 matmuls run
# several times faster with AMX / AVX512-BF16 than with AVX2 alone, so every timing names them
FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")

# The STEAM work the speed benchmarks time: fixed buffers and every re-route kept, written out so a
# baseline checkout (whose SteamConfig defaults may differ) does the same work. SteamConfig(**STEAM_WORK).
STEAM_WORK = dict(max_points=128, pair_group=4, max_rerouted=64, max_delayed=16, reroute_check=False)
SETTINGS = ("work", "defaults")


def steam_fields(setting: str) -> dict:
    """The SteamConfig fields of a benchmark's ``--setting``: ``work`` (``STEAM_WORK``) or
    ``defaults`` (none: the source's own ``SteamConfig()``)."""
    if setting not in SETTINGS:
        raise ValueError(f"setting must be one of {SETTINGS}, got {setting!r}")
    return STEAM_WORK if setting == "work" else {}


def cpu() -> dict:
    """{'model', 'cores', 'flags'}; model 'unknown' where /proc/cpuinfo is absent (macOS)."""
    model, flags = "unknown", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and model == "unknown":
                    model = value.strip()
                elif key.strip() == "flags" and not flags:
                    flags = set(value.split())
    except OSError:
        model = platform.processor() or "unknown"
    return {"model": model, "cores": os.cpu_count(), "flags": [f for f in FLAGS if f in flags]}


def describe() -> str:
    """The CPU in one phrase, e.g. 'AMD EPYC 7B13, 2 cores, avx2 (no avx512f/avx512_bf16/amx_bf16)'."""
    c = cpu()
    missing = [f for f in FLAGS if f not in c["flags"]]
    has = "/".join(c["flags"]) or "none of " + "/".join(FLAGS)
    return f"{c['model']}, {c['cores']} cores, {has}" + (f" (no {'/'.join(missing)})" if missing and c["flags"] else "")


def stack() -> dict:
    """Versions of the software stack that a timing depends on (jax is imported here)."""
    import jax
    import jaxlib
    import numpy as np

    return {"python": platform.python_version(), "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "numpy": np.__version__, "backend": jax.default_backend(), "devices": jax.device_count()}


def provenance(name: str, setup: str = "") -> str:
    """The header line of a benchmark's output: what ran, when, on which CPU and stack, with which
    command, and the setup it measured."""
    s = stack()
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    cmd = " ".join([os.path.relpath(sys.argv[0]) if sys.argv and sys.argv[0] else name, *sys.argv[1:]])
    return (f"# {name} {now}; {describe()}; python {s['python']}, jax {s['jax']} ({s['backend']}, "
            f"{s['devices']} device(s)), numpy {s['numpy']}; `python {cmd}`" + (f"; {setup}" if setup else ""))


@dataclass
class Timing:
    """One measured function: the first call apart, then one (wall, CPU) pair per round."""

    compile_s: float
    walls: list = field(default_factory=list)
    cpus: list = field(default_factory=list)
    compile_cpu_s: float | None = None  # process CPU seconds of the first call

    @property
    def wall(self) -> float:
        """Median wall seconds per call."""
        return statistics.median(self.walls)

    @property
    def cpu(self) -> float:
        """Median process CPU seconds per call (all threads)."""
        return statistics.median(self.cpus)

    @property
    def wall_min(self) -> float:
        """Least disturbed wall seconds per call."""
        return min(self.walls)

    @property
    def cpu_min(self) -> float:
        return min(self.cpus)


def _block(out):
    if out is not None:
        import jax

        jax.block_until_ready(out)


def call_once(fn) -> tuple[float, float]:
    """(wall s, process CPU s) of one call of ``fn()``, ended by ``block_until_ready`` on its result."""
    t0, c0 = time.perf_counter(), time.process_time()
    _block(fn())
    return time.perf_counter() - t0, time.process_time() - c0


def measure(fns: dict, repeats: int, *, warmup: int = 0, prepare=None, on_round=None) -> dict:
    """Time the zero-argument callables ``fns`` (name -> fn) against each other.

    Each is called once first (its wall time is ``compile_s``) and ``warmup`` more times untimed; then
    ``repeats`` rounds call every function once, in the order of ``fns``. ``prepare(name)``, if given,
    runs before every call, outside the timed region (e.g. to restore donated inputs);
    ``on_round(round_index, timings)`` after every round (progress lines).
    -> name -> Timing."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    out = {}
    for name, fn in fns.items():
        if prepare:
            prepare(name)
        w, c = call_once(fn)
        out[name] = Timing(compile_s=w, compile_cpu_s=c)
        for _ in range(warmup):
            if prepare:
                prepare(name)
            _block(fn())
    for r in range(repeats):
        for name, fn in fns.items():
            if prepare:
                prepare(name)
            w, c = call_once(fn)
            out[name].walls.append(w)
            out[name].cpus.append(c)
        if on_round:
            on_round(r, out)
    return out


def profile_parts(fn, args, calls: int, parts_of: dict):
    """Run ``fn(*args)`` ``calls`` times under jax.profiler -> (part -> wall ms per call, wall s per call,
    process CPU s per call, part -> thunks run per call). ``parts_of``: HLO instruction name -> part
    (each thunk is named after its instruction; a thunk whose name is not in it is not counted)."""
    import collections
    import glob
    import tempfile

    import jax
    from jax.profiler import ProfileData

    jax.block_until_ready(fn(*args))  # compiled and warm
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(calls):
            jax.block_until_ready(fn(*args))
        wall, cpu = (time.perf_counter() - t0) / calls, (time.process_time() - c0) / calls
        jax.profiler.stop_trace()
        data = ProfileData.from_file(glob.glob(os.path.join(d, "**", "*.xplane.pb"), recursive=True)[0])
    ms, runs = collections.Counter(), collections.Counter()
    for plane in data.planes:
        for line in plane.lines:
            for ev in line.events:
                if ev.name in parts_of:
                    ms[parts_of[ev.name]] += ev.duration_ns / 1e6 / calls
                    runs[parts_of[ev.name]] += 1 / calls
    return ms, wall, cpu, runs


def ratio(value: float, base: float, fmt: str = "{:.2f}x") -> str:
    """``value / base`` formatted, 'n/a' when there is no baseline."""
    if base is None or value is None or base == 0:
        return "n/a"
    return fmt.format(value / base)


def add_child_flags(ap) -> None:
    """The hidden ``--child --cell C --arm A`` flags of a script that runs each (cell, arm) in its own
    process (``run_child``)."""
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--cell", help=argparse.SUPPRESS)
    ap.add_argument("--arm", help=argparse.SUPPRESS)


def parse_cells(ap, argv, known, child):
    """Parse ``argv`` with ``ap`` (which has ``--cells`` and the ``add_child_flags`` flags). In a child
    process run ``child(args)`` and return None; else return the args with ``cells`` as a list, every
    name one of ``known`` (else ``ap.error`` naming the unknown ones)."""
    a = ap.parse_args(argv)
    if a.child:
        child(a)
        return None
    a.cells = [c for c in a.cells.split(",") if c]
    unknown = [c for c in a.cells if c not in known]
    if unknown or not a.cells:
        ap.error(f"unknown cells {unknown}; expected some of {sorted(known)}")
    return a


def run_child(script, cell: str, arm: str, args, *, cwd, env=None) -> dict:
    """Run ``script --child --cell cell --arm arm *args`` in a fresh interpreter; its last stdout line,
    parsed as JSON (a failure raises with the child's stderr)."""
    cmd = [sys.executable, str(script), "--child", "--cell", cell, "--arm", arm, *map(str, args)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=cwd)
    if out.returncode != 0:
        raise RuntimeError(f"{cell}/{arm} under {cwd} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])
