"""CPU stack benchmark for MAPF-GPT (issue 15): dots, policy forward and train step, per JAX stack,
matmul form, chunk size and XLA:CPU flag set, with ratios against a baseline measured in the same run.

    # one stack (this interpreter), default option grid:
    python experiments/bench_cpu_stack.py
    # two stacks side by side (the first --python is the baseline stack):
    python experiments/bench_cpu_stack.py --python .venv/bin/python --python /work/venv_new/bin/python
    # smaller / larger grids:
    python experiments/bench_cpu_stack.py --parts dots fwd --models 3l128 --flags default onednn

Each (interpreter, flag set) runs as a subprocess (``--worker``) because XLA_FLAGS is read at
import; the driver repeats the whole grid ``--rounds`` times, interleaved, so a change of load on the
shared machine hits every cell alike, and reports the median over rounds of each cell's median over
``--repeats`` timed calls (after a compile call and a warm-up call). ``uptime`` is printed before and
after every worker.

Matmul forms (``--variants``), all with float32 params, LayerNorm, softmax and residual stream:
  f32       float32 dots (today's inference default)
  bf16-out  bf16 x bf16 -> bf16 dots, flax ``Dense(dtype=bf16)`` (today's training default)
  f32-out   bf16 x bf16 -> float32 dots (``preferred_element_type``; custom VJP keeps the backward
            dots bf16 x bf16 -> float32 too)
Baseline of every ratio: the first interpreter, flag set 'default', model as written today
(forward: f32 at chunk 16; train: bf16-out, micro-batch 32), in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _machine

REPO = Path(__file__).resolve().parents[1]

#: XLA:CPU flag sets (names in jaxlib 0.7.1 and 0.10.2 alike; unknown flags abort XLA, so the
#: worker reports an error row instead of a number). Thread settings: XLA:CPU sizes its pool from
#: the visible cores; ``1core`` pins the worker to one core (taskset) to show the threading gain.
FLAG_SETS = {
    "default": {},
    "onednn": {"XLA_FLAGS": "--xla_cpu_use_onednn=true"},
    "no-xnnpack": {"XLA_FLAGS": "--xla_cpu_use_xnnpack=false"},
    "no-eigen-mt": {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false"},
    "1core": {"_TASKSET": "0"},
}

MODELS = {"3l128": (3, 4, 128), "2M": (5, 5, 160)}
VARIANTS = ("f32", "bf16-out", "f32-out")


# ----------------------------------------------------------------------------------------- worker
def _median_time(fn, repeats):
    """(median wall seconds, median process CPU seconds, all threads) of ``repeats`` calls."""
    fn()  # compile
    fn()  # warm-up
    ts, cs = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return statistics.median(ts), statistics.median(cs)


def _row(part, case, form, work, times, unit):
    dt, ct = times
    return {"part": part, "case": case, "form": form, "value": work / dt, "cpu_value": work / max(ct, 1e-9),
            "unit": unit}


def _dot_rows(models, repeats):
    import jax
    import jax.numpy as jnp

    shapes = [("2048^2", (2048, 2048), (2048, 2048))]
    for name in models:
        _, nh, d = MODELS[name]
        rows = 16 * 256  # one forward chunk of 16 sequences
        shapes += [(f"{name} qkv {rows}x{d}x{3 * d}", (rows, d), (d, 3 * d)),
                   (f"{name} fc {rows}x{d}x{4 * d}", (rows, d), (d, 4 * d)),
                   (f"{name} proj {rows}x{4 * d}x{d}", (rows, 4 * d), (4 * d, d)),
                   (f"{name} attn {16 * nh}x(256x{d // nh}x256)", (16 * nh, 256, d // nh), (16 * nh, d // nh, 256))]
    out = _Rows()
    for label, sa, sb in shapes:
        flops = 2 * sa[-2] * sa[-1] * sb[-1] * (sa[0] if len(sa) == 3 else 1)
        ka, kb = jax.random.split(jax.random.PRNGKey(0))
        a32, b32 = jax.random.normal(ka, sa), jax.random.normal(kb, sb)
        for form, (a, b, pref) in {"f32": (a32, b32, None),
                                   "bf16->f32": (a32.astype(jnp.bfloat16), b32.astype(jnp.bfloat16), jnp.float32),
                                   "bf16->bf16": (a32.astype(jnp.bfloat16), b32.astype(jnp.bfloat16), None)}.items():
            f = jax.jit(lambda a, b, pref=pref: jnp.matmul(a, b, preferred_element_type=pref))
            try:
                out.append(_row("dot", label, form, flops / 1e9, _median_time(lambda: f(a, b).block_until_ready(),
                                                                           repeats), "GFLOP/s"))
            except Exception as e:  # noqa: BLE001 - report, do not abort the grid
                out.append({"part": "dot", "case": label, "form": form, "error": str(e).splitlines()[0][-120:]})
    return out


def _fwd_rows(models, variants, chunks, n_seqs, repeats):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from steam_jax.policies.mapf_gpt import model as gpt

    out = _Rows()
    toks = jnp.asarray(np.random.default_rng(0).integers(0, 67, (n_seqs, 256)), jnp.int32)
    for name in models:
        cfg = gpt.GPTConfig(*MODELS[name])
        params = gpt.init_params(cfg, jax.random.PRNGKey(0))
        for var in variants:
            kw = {"dtype": "float32"} if var == "f32" else {"dtype": "bfloat16", "bf16_dot": var}
            for chunk in chunks:
                try:
                    tt = _median_time(lambda: gpt.apply(cfg, params, toks, chunk_size=chunk, **kw).block_until_ready(),
                                      repeats)
                    out.append(_row("fwd", f"{name} chunk {chunk}", var, n_seqs, tt, "seq/s"))
                except Exception as e:  # noqa: BLE001
                    out.append({"part": "fwd", "case": f"{name} chunk {chunk}", "form": var,
                                "error": str(e).splitlines()[0][-120:]})
    return out


def _train_rows(models, variants, micros, batch, repeats):
    import functools

    import jax
    import jax.numpy as jnp
    import numpy as np

    from steam_jax.policies.mapf_gpt import model as gpt
    from steam_jax.train import trainer

    out = _Rows()
    make_module = gpt.make_module
    for name in models:
        nl, nh, d = MODELS[name]
        for var in variants:
            # The trainer builds its module with this stack's default bf16 form; pin the form under test
            # (benchmark-only patch of this process; the step function itself is the trainer's).
            trainer.make_module = functools.partial(make_module, bf16_dot=None if var == "f32" else var)
            trainer._make_train_step.cache_clear()
            for micro in micros:
                case = f"{name} batch {batch} micro {micro}"
                try:
                    cfg = trainer.TrainConfig(n_layer=nl, n_head=nh, n_embd=d, batch_size=batch, micro_batch=micro,
                                              dtype="float32" if var == "f32" else "bfloat16")
                    params = gpt.init_params(cfg.model_config(), jax.random.PRNGKey(0))
                    state = {"p": params, "o": trainer.make_optimizer(cfg).init(params)}
                    step = trainer.make_train_step(cfg)
                    rng = np.random.default_rng(0)
                    tok = jnp.asarray(rng.integers(0, 67, (cfg.accum_steps, micro, 256)).astype(np.int8))
                    lab = jnp.asarray(rng.integers(0, 5, (cfg.accum_steps, micro)).astype(np.int8))

                    def run():
                        state["p"], state["o"], m = step(state["p"], state["o"], tok, lab)
                        jax.block_until_ready(m)

                    out.append(_row("train", case, var, batch, _median_time(run, repeats), "samples/s"))
                except Exception as e:  # noqa: BLE001
                    out.append({"part": "train", "case": case, "form": var, "error": str(e).splitlines()[0][-120:]})
    trainer.make_module = make_module
    return out


def worker(spec: dict) -> None:
    import jax
    import jaxlib
    import numpy as np

    print(json.dumps({"meta": {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "numpy": np.__version__,
                               "devices": str(jax.devices()), "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
                               "cpus": len(os.sched_getaffinity(0))}}), flush=True)
    if "dots" in spec["parts"]:
        _dot_rows(spec["models"], spec["repeats"])
    if "fwd" in spec["parts"]:
        _fwd_rows(spec["models"], spec["variants"], spec["chunks"], spec["n_seqs"], spec["repeats"])
    if "train" in spec["parts"]:
        _train_rows(spec["models"], spec["variants"], spec["micros"], spec["batch"], spec["repeats"])


class _Rows(list):
    """Collects result rows and prints each one as soon as it is measured (progress in the log)."""

    def append(self, row):
        print(json.dumps(row), flush=True)
        super().append(row)


# ----------------------------------------------------------------------------------------- driver
def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "load %.2f %.2f %.2f" % os.getloadavg()


def run_worker(python: str, flag_set: str, spec: dict, log) -> tuple[dict, list[dict]]:
    env = dict(os.environ)
    fs = dict(FLAG_SETS[flag_set])
    cpu = fs.pop("_TASKSET", None)
    env.update(fs)
    env.setdefault("PYTHONPATH", str(REPO))
    cmd = [python, str(Path(__file__).resolve()), "--worker", json.dumps(spec)]
    if cpu is not None:
        cmd = ["taskset", "-c", cpu] + cmd
    print(f"# {python} [{flag_set}] before: {_uptime()}", file=log, flush=True)
    t0 = time.time()
    meta, rows = {}, []
    errf = tempfile.TemporaryFile(mode="w+")  # a file, not a pipe: a chatty stderr cannot block the worker
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=errf, text=True, env=env, cwd=str(REPO)) as p:
        for line in p.stdout:  # rows arrive as they are measured: echo them as progress
            if line.startswith("{"):
                d = json.loads(line)
                meta = d["meta"] if "meta" in d else meta
                if "meta" not in d:
                    rows.append(d)
                print(f"#   {line.strip()}", file=log, flush=True)
    errf.seek(0)
    err = errf.read()
    errf.close()
    print(f"# {python} [{flag_set}] after {time.time() - t0:.0f} s: {_uptime()}", file=log, flush=True)
    if p.returncode:
        tail = (err.strip().splitlines() or ["?"])[-1]
        rows.append({"part": "worker", "case": "exit", "form": str(p.returncode), "error": tail[-200:]})
    return meta, rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--python", action="append", help="interpreter(s) to compare; the first is the baseline "
                    "(default: this one)")
    ap.add_argument("--parts", nargs="+", default=["dots", "fwd", "train"], choices=["dots", "fwd", "train"])
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--flags", nargs="+", default=["default"], choices=list(FLAG_SETS))
    ap.add_argument("--chunks", nargs="+", type=int, default=[16, 64])
    ap.add_argument("--micros", nargs="+", type=int, default=[32])
    ap.add_argument("--n-seqs", type=int, default=256, help="sequences per forward call")
    ap.add_argument("--batch", type=int, default=64, help="samples per train step")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", help="also write all rows here")
    args = ap.parse_args(argv)
    if args.worker:
        worker(json.loads(args.worker))
        return 0
    for name, v in [("repeats", args.repeats), ("rounds", args.rounds), ("n-seqs", args.n_seqs), ("batch", args.batch)]:
        if v < 1:
            raise ValueError(f"--{name} must be >= 1, got {v}")
    if any(c < 1 for c in args.chunks + args.micros):
        raise ValueError("--chunks / --micros must be positive")
    if any(args.batch % m for m in args.micros):
        raise ValueError(f"--batch {args.batch} must be a multiple of every --micros {args.micros}")
    pythons = args.python or [sys.executable]
    for py in pythons:
        if not Path(py).exists():
            raise ValueError(f"--python {py} does not exist")
    spec = {k: getattr(args, k) for k in ("parts", "models", "variants", "chunks", "micros", "n_seqs", "batch", "repeats")}
    # the baseline cells must be in the grid
    if "fwd" in args.parts:
        spec["variants"] = sorted(set(spec["variants"]) | {"f32"}, key=VARIANTS.index)
        spec["chunks"] = sorted(set(spec["chunks"]) | {16})
    if "train" in args.parts:
        spec["variants"] = sorted(set(spec["variants"]) | {"bf16-out"}, key=VARIANTS.index)
        spec["micros"] = sorted(set(spec["micros"]) | {32})
    flags = ["default"] + [f for f in args.flags if f != "default"]
    print(f"# bench_cpu_stack {time.strftime('%Y-%m-%d %H:%M:%S %Z')} on {os.uname().nodename}, "
          f"{_machine.describe()}; start: {_uptime()}")
    print(f"# spec {json.dumps(spec)} flags {flags} rounds {args.rounds}")
    cells: dict[tuple, list[float]] = {}
    cpu_cells: dict[tuple, list[float]] = {}
    errors: dict[tuple, str] = {}
    stacks = {}
    for rnd in range(args.rounds):
        for py in pythons:
            for fl in flags:
                meta, rows = run_worker(py, fl, spec, sys.stdout)
                stacks[py] = meta or stacks.get(py, {})
                for r in rows:
                    key = (py, fl, r["part"], r["case"], r["form"])
                    if "error" in r:
                        errors[key] = r["error"]
                    else:
                        cells.setdefault(key, []).append(r["value"])
                        cpu_cells.setdefault(key, []).append(r["cpu_value"])
    for py in pythons:
        m = stacks.get(py, {})
        print(f"# stack {py}: jax {m.get('jax')} jaxlib {m.get('jaxlib')} numpy {m.get('numpy')}")
    med = {k: statistics.median(v) for k, v in cells.items()}
    cmed = {k: statistics.median(v) for k, v in cpu_cells.items()}
    base_py = pythons[0]
    base = {"dot": None,
            "fwd": lambda case: (base_py, "default", "fwd", case.rsplit(" chunk", 1)[0] + " chunk 16", "f32"),
            "train": lambda case: (base_py, "default", "train", case.rsplit(" micro", 1)[0] + " micro 32", "bf16-out")}
    # wall: throughput per wall second (what a job sees on this machine at this load); cpu: per CPU-second
    # of the worker process, all threads (what a CPU-hour buys; steadier when the machine is shared).
    print("\n| part | case | stack | flags | form | unit | wall | x base | per CPU-s | x base |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    keys = sorted(set(med) | set(errors), key=lambda k: (["dot", "fwd", "train", "worker"].index(k[2]), k[3],
                                                          pythons.index(k[0]), flags.index(k[1]), k[4]))
    for k in keys:
        py, fl, part, case, form = k
        label = f"jax {stacks.get(py, {}).get('jax', '?')}"
        if k in errors:
            print(f"| {part} | {case} | {label} | {fl} | {form} | | error: {errors[k]} | | | |")
            continue
        if part == "dot":
            bk = (base_py, "default", "dot", case, "f32")
        else:
            bk = base[part](case)
        ratio = f"{med[k] / med[bk]:.2f}" if bk in med else "n/a"
        cratio = f"{cmed[k] / cmed[bk]:.2f}" if bk in cmed else "n/a"
        unit = {"dot": "GFLOP/s", "fwd": "seq/s", "train": "samples/s"}[part]
        print(f"| {part} | {case} | {label} | {fl} | {form} | {unit} | {med[k]:.1f} | {ratio} | {cmed[k]:.1f} | {cratio} |")
    print(f"\n# baseline: dots -> f32 on {base_py} default flags; fwd -> f32 chunk 16; train -> bf16-out micro 32")
    print(f"# end: {_uptime()}")
    if args.json:
        Path(args.json).write_text(json.dumps({"spec": spec, "stacks": stacks, "median": [list(k) + [v, cmed[k]] for k, v in med.items()],
                                               "errors": [list(k) + [v] for k, v in errors.items()]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
