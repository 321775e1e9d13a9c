"""Network forward and train-step throughput of every policy, per matmul form / dtype, JAX stack and
XLA:CPU flag set, with ratios against a baseline measured in the same run.

    # this interpreter, default grid (MAPF-GPT 2l64 and 2M, PRIMAL2):
    python experiments/bench/network.py
    # two stacks side by side (the first --python is the baseline stack):
    python experiments/bench/network.py --python .venv/bin/python --python OTHER_VENV/bin/python
    # smaller / larger grids:
    python experiments/bench/network.py --parts dots gpt-fwd --models 3l128 --flags default onednn
    python experiments/bench/network.py --parts p2-train --p2-data DATA_DIR --p2-lanes 8x2,16x1

Parts (``--parts``):
  dots       the matmuls of the chosen MAPF-GPT shapes and a 2048^2 one (GFLOP/s): f32, bf16 x bf16
             -> f32 and bf16 x bf16 -> bf16 dots
  gpt-fwd    MAPF-GPT forward on ``--n-seqs`` sequences (seq/s) per model, form and chunk size
  gpt-train  the MAPF-GPT trainer's jitted step (grad accumulation over micro-batches, AdamW) on random
             tokens (samples/s) per model, form and micro-batch
  p2-fwd     PRIMAL2 ``network_apply`` (one step, own LSTM state each) on ``--p2-batch`` agents
  p2-train   the PRIMAL2 trainer's jitted step (replay the chunk in JAX, observe, forward + backward +
             Nadam) at ``--p2-lanes`` / ``--p2-chunk-len`` on a synthetic maze episode per lane
             group (``--p2-data`` takes the first episodes of a data-primal2 dataset instead); the
             lanes are restored before every timed call, so each call replays the same chunk
  p2-net     the network's part of that step alone (loss, gradient, Nadam on fixed inputs)
  p2-conv    one 3x3 128->128 conv on (512, 11, 11, 128), the layers holding ~80 % of PRIMAL2's FLOPs:
             XLA's float32 conv vs the bf16 dot form, forward and forward + backward
MAPF-GPT matmul forms (``--variants``), all with float32 params, LayerNorm, softmax and residual
stream: ``f32``; ``bf16-out`` (bf16 x bf16 -> bf16 dots, flax ``Dense(dtype=bf16)``); ``f32-out``
(bf16 x bf16 -> float32 dots, ``preferred_element_type``, the backward dots too). PRIMAL2 forms:
``float32`` and ``bfloat16`` (bf16 x bf16 -> f32 dots, ``policies/primal2/network.py``).

Each (interpreter, flag set) runs as a subprocess (``--worker``) because XLA_FLAGS is read at import;
inside a worker the forms of one case are timed against each other by ``_timing.measure`` (first
call apart, one warm-up call, then ``--repeats`` interleaved rounds, medians), and the driver repeats
the whole grid ``--rounds`` times, interleaved over interpreters and flag sets, and reports the
median over rounds. Both throughput per wall second and per process CPU-second (all threads) are
printed. Baselines of the ratios, all from the first interpreter with flag set ``default``: dots ->
f32 dot of the same shape; gpt-fwd -> f32 at chunk 16 of the same model; gpt-train -> bf16-out at
micro-batch 32 of the same model; p2-* -> float32 of the same case.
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

import _timing

REPO = Path(__file__).resolve().parents[2]

#: XLA:CPU flag sets (unknown flags abort XLA, so the worker reports an error row instead of a number).
#: XLA:CPU sizes its thread pool from the visible cores; ``1core`` pins the worker to one core
#: (taskset) to show the threading gain.
FLAG_SETS = {
    "default": {},
    "onednn": {"XLA_FLAGS": "--xla_cpu_use_onednn=true"},
    "no-xnnpack": {"XLA_FLAGS": "--xla_cpu_use_xnnpack=false"},
    "no-eigen-mt": {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false"},
    "1core": {"_TASKSET": "0"},
}

#: MAPF-GPT shapes (layers, heads, width): the shipped default, the earlier 3-layer one, the official 2M
MODELS = {"2l64": (2, 2, 64), "3l128": (3, 4, 128), "2M": (5, 5, 160)}
VARIANTS = ("f32", "bf16-out", "f32-out")
P2_DTYPES = ("float32", "bfloat16")
PARTS = ("dots", "gpt-fwd", "gpt-train", "p2-fwd", "p2-train", "p2-net", "p2-conv")
UNITS = {"dots": "GFLOP/s", "gpt-fwd": "seq/s", "gpt-train": "samples/s", "p2-fwd": "agent-steps/s",
         "p2-train": "samples/s", "p2-net": "samples/s", "p2-conv": "GFLOP/s"}


# ----------------------------------------------------------------------------------------- worker
class _Rows(list):
    """Collects result rows and prints each one as soon as it is measured (progress in the log)."""

    def append(self, row):
        print(json.dumps(row), flush=True)
        super().append(row)


def _case(out, part, case, fns: dict, work: float, repeats: int, prepare=None, work_of=None):
    """Time the forms ``fns`` (form -> zero-argument callable) of one case against each other; one
    row per form (``work`` units per call, or ``work_of(form)``), or one error row for the case."""
    try:
        t = _timing.measure(fns, repeats, warmup=1, prepare=prepare)
    except Exception as e:  # noqa: BLE001 - report, do not abort the grid
        for form in fns:
            out.append({"part": part, "case": case, "form": form, "error": str(e).splitlines()[0][-120:]})
        return
    for form, x in t.items():
        w = work_of(form) if work_of else work
        out.append({"part": part, "case": case, "form": form, "value": w / x.wall, "cpu_value": w / max(x.cpu, 1e-9)})


def _dots(spec, out):
    import jax
    import jax.numpy as jnp

    shapes = [("2048^2", (2048, 2048), (2048, 2048))]
    for name in spec["models"]:
        _, nh, d = MODELS[name]
        rows = 16 * 256  # one forward chunk of 16 sequences
        shapes += [(f"{name} qkv {rows}x{d}x{3 * d}", (rows, d), (d, 3 * d)),
                   (f"{name} fc {rows}x{d}x{4 * d}", (rows, d), (d, 4 * d)),
                   (f"{name} proj {rows}x{4 * d}x{d}", (rows, 4 * d), (4 * d, d)),
                   (f"{name} attn {16 * nh}x(256x{d // nh}x256)", (16 * nh, 256, d // nh), (16 * nh, d // nh, 256))]
    for label, sa, sb in shapes:
        flops = 2 * sa[-2] * sa[-1] * sb[-1] * (sa[0] if len(sa) == 3 else 1)
        ka, kb = jax.random.split(jax.random.PRNGKey(0))
        a32, b32 = jax.random.normal(ka, sa), jax.random.normal(kb, sb)
        a16, b16 = a32.astype(jnp.bfloat16), b32.astype(jnp.bfloat16)
        f = jax.jit(lambda a, b, pref: jnp.matmul(a, b, preferred_element_type=pref), static_argnums=2)
        fns = {"f32": lambda: f(a32, b32, None), "bf16->f32": lambda: f(a16, b16, jnp.float32),
               "bf16->bf16": lambda: f(a16, b16, None)}
        _case(out, "dots", label, fns, flops / 1e9, spec["repeats"])


def _gpt_fwd(spec, out):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from steam_jax.policies.mapf_gpt import model as gpt

    toks = jnp.asarray(np.random.default_rng(0).integers(0, 67, (spec["n_seqs"], 256)), jnp.int32)
    for name in spec["models"]:
        cfg = gpt.GPTConfig(*MODELS[name])
        params = gpt.init_params(cfg, jax.random.PRNGKey(0))
        for chunk in spec["chunks"]:
            fns = {}
            for var in spec["variants"]:
                kw = {"dtype": "float32"} if var == "f32" else {"dtype": "bfloat16", "bf16_dot": var}
                fns[var] = lambda kw=kw, chunk=chunk: gpt.apply(cfg, params, toks, chunk_size=chunk, **kw)
            _case(out, "gpt-fwd", f"{name} chunk {chunk}", fns, spec["n_seqs"], spec["repeats"])


def _gpt_train(spec, out):
    import functools

    import jax
    import jax.numpy as jnp
    import numpy as np

    from steam_jax.policies.mapf_gpt import model as gpt
    from steam_jax.train import trainer

    make_module = gpt.make_module
    batch = spec["batch"]
    try:
        for name in spec["models"]:
            nl, nh, d = MODELS[name]
            for micro in spec["micros"]:
                fns = {}
                for var in spec["variants"]:
                    # The trainer builds its module with this stack's default bf16 form; pin the form
                    # under test (a patch of this benchmark process; the step is the trainer's own).
                    trainer.make_module = functools.partial(make_module, bf16_dot=None if var == "f32" else var)
                    trainer._make_train_step.cache_clear()
                    cfg = trainer.TrainConfig(n_layer=nl, n_head=nh, n_embd=d, batch_size=batch, micro_batch=micro,
                                              dtype="float32" if var == "f32" else "bfloat16")
                    params = gpt.init_params(cfg.model_config(), jax.random.PRNGKey(0))
                    state = {"p": params, "o": trainer.make_optimizer(cfg).init(params)}
                    step = trainer.make_train_step(cfg)
                    rng = np.random.default_rng(0)
                    tok = jnp.asarray(rng.integers(0, 67, (cfg.accum_steps, micro, 256)).astype(np.int8))
                    lab = jnp.asarray(rng.integers(0, 5, (cfg.accum_steps, micro)).astype(np.int8))

                    def run(state=state, step=step, tok=tok, lab=lab):
                        state["p"], state["o"], m = step(state["p"], state["o"], tok, lab)
                        return m

                    fns[var] = run
                _case(out, "gpt-train", f"{name} batch {batch} micro {micro}", fns, batch, spec["repeats"])
    finally:
        trainer.make_module = make_module


def _p2_synthetic_episode(n: int, world: int, seed: int = 0) -> dict:
    """A PRIMAL2 training-distribution maze instance with n agents, padded like the shards."""
    import numpy as np

    from steam_jax.maps import pad_obstacles
    from steam_jax.train import primal2_data as pd

    cfg = pd.Primal2DataConfig(world_min=world, world_max=world, agents=(n,), warehouse_fraction=0.0,
                               pad_to=2 * (world // 2) + 1)
    for j in range(seed, seed + 100):
        meta, obst, starts, goals = pd.episode_instance(cfg, j)
        if obst is not None:
            p = cfg.pad_to
            return {"obstacles": pad_obstacles(obst, (p, p)), "starts": np.asarray(starts, np.int32),
                    "goals": np.asarray(goals, np.int32), "map_shape": np.asarray(obst.shape, np.int32)}
    raise RuntimeError(f"no world-{world} instance fits {n} agents")


def _p2_lane_inputs(spec, cfg):
    """-> (lane groups, actions, labels, valid) tuples for one chunk of every lane group."""
    import jax.numpy as jnp
    import numpy as np

    from steam_jax.train import primal2_trainer as tr

    if spec["p2_data"]:
        lanes = tr._Lanes(spec["p2_data"], cfg)
        a, lb, v = lanes.next_batch()
        return tuple(lanes.states), tuple(map(jnp.asarray, a)), tuple(map(jnp.asarray, lb)), tuple(map(jnp.asarray, v))
    rng = np.random.default_rng(0)
    groups, acts, labs, vals = [], [], [], []
    for gi, (n, num) in enumerate(cfg.lanes):
        ep = _p2_synthetic_episode(n, spec["p2_world"], seed=gi)
        groups.append(tr._empty_group_state(num, ep, cfg.replay_on_target))
        acts.append(jnp.asarray(rng.integers(0, 5, (num, cfg.chunk_len, n)), jnp.int32))
        labs.append(jnp.asarray(rng.integers(0, 5, (num, cfg.chunk_len, n)), jnp.int32))
        vals.append(jnp.ones((num, cfg.chunk_len), bool))
    return tuple(groups), tuple(acts), tuple(labs), tuple(vals)


def _p2_train_config(spec, dtype=None):
    from steam_jax.train import primal2_trainer as tr
    from steam_jax.train.cli import parse_lanes as _lanes

    kw = {"dtype": dtype} if dtype else {}
    return tr.Primal2TrainConfig(lanes=_lanes(spec["p2_lanes"]), chunk_len=spec["p2_chunk_len"], **kw)


def _p2_fwd(spec, out):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from steam_jax.policies.primal2.network import init_params, network_apply, zero_carry

    p = init_params(jax.random.PRNGKey(0))
    b = spec["p2_batch"]
    rng = np.random.default_rng(1)
    maps = jnp.asarray(rng.integers(0, 2, (b, 11, 11, 11)), jnp.float32)
    vec = jnp.asarray(rng.normal(size=(b, 3)), jnp.float32)
    carry = zero_carry(b)
    fns = {dt: (lambda dt=dt: network_apply(p, maps, vec, carry, dtype=dt)[0]) for dt in P2_DTYPES}
    _case(out, "p2-fwd", f"batch {b}", fns, b, spec["repeats"])


def _p2_train(spec, out):
    import jax
    import jax.numpy as jnp

    from steam_jax.policies.primal2.network import init_params
    from steam_jax.train import primal2_trainer as tr

    base = _p2_train_config(spec)
    groups0, acts, labs, vals = _p2_lane_inputs(spec, base)
    state, fns, last = {}, {}, {}
    for dt in P2_DTYPES:
        cfg = _p2_train_config(spec, dt)
        params = init_params(jax.random.PRNGKey(0))
        state[dt] = {"params": params, "opt": tr.make_optimizer(cfg).init(params), "groups": None}
        step = tr.make_train_step(cfg)

        def call(dt=dt, step=step):
            s = state[dt]  # the step donates params, optimiser state and lanes: feed its outputs back
            s["params"], s["opt"], _, m = step(s["params"], s["opt"], s["groups"], acts, labs, vals)
            last[dt] = m
            return m

        fns[dt] = call

    def prepare(dt):
        state[dt]["groups"] = jax.tree_util.tree_map(jnp.copy, groups0)  # every call replays the same chunk

    _case(out, "p2-train", f"lanes {spec['p2_lanes']} T={spec['p2_chunk_len']}", fns, 0, spec["repeats"],
          prepare=prepare, work_of=lambda dt: float(last[dt]["valid"]))


def _p2_net(spec, out):
    import jax
    import jax.numpy as jnp
    import optax

    from steam_jax.policies.primal2.network import init_params
    from steam_jax.train import primal2_trainer as tr

    base = _p2_train_config(spec)
    groups0, acts, labs, vals = _p2_lane_inputs(spec, base)
    _, maps, vecs, lab, mask, carry0, _ = jax.jit(lambda g, a, lb, v: tr._sequences(base.replay_on_target, g, a, lb, v))(
        groups0, acts, labs, vals)
    fns, state = {}, {}
    for dt in P2_DTYPES:
        opt = tr.make_optimizer(base)
        params = init_params(jax.random.PRNGKey(0))
        state[dt] = [params, opt.init(params)]

        @jax.jit
        def step(p, o, inputs, dt=dt, opt=opt):  # inputs as arguments: no jit-time constants
            maps, vecs, lab, mask, carry0 = inputs
            count = jnp.maximum(jnp.sum(mask), 1)
            loss, g = jax.value_and_grad(lambda q: jnp.sum(tr._nll(dt, q, maps, vecs, lab, mask, carry0)[0]) / count)(p)
            u, o = opt.update(g, o, p)
            return optax.apply_updates(p, u), o, loss

        def call(dt=dt, step=step):
            p, o, loss = step(*state[dt], (maps, vecs, lab, mask, carry0))
            state[dt] = [p, o]
            return loss

        fns[dt] = call
    _case(out, "p2-net", f"lanes {spec['p2_lanes']} T={spec['p2_chunk_len']}", fns, float(jnp.sum(mask)), spec["repeats"])


def _p2_conv(spec, out):
    import jax
    import jax.numpy as jnp
    from jax import lax

    from steam_jax.policies.primal2.network import _conv_bf16_f32

    x = jax.random.normal(jax.random.PRNGKey(0), (512, 11, 11, 128))
    w = 0.03 * jax.random.normal(jax.random.PRNGKey(1), (3, 3, 128, 128))
    t_ = jax.random.normal(jax.random.PRNGKey(2), x.shape)
    convs = {"float32": lambda x, w: lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                                              precision=lax.Precision.HIGHEST),
             "bfloat16": lambda x, w: _conv_bf16_f32(x, w, "SAME")}
    gflop = 2 * 512 * 121 * 9 * 128 * 128 / 1e9
    fwd = {k: jax.jit(c) for k, c in convs.items()}
    bwd = {k: jax.jit(jax.grad(lambda x, w, c=c: jnp.sum(c(x, w) * t_), argnums=(0, 1))) for k, c in convs.items()}
    _case(out, "p2-conv", "3x3 128->128 forward", {k: (lambda f=f: f(x, w)) for k, f in fwd.items()}, gflop, spec["repeats"])
    _case(out, "p2-conv", "3x3 128->128 forward+backward", {k: (lambda f=f: f(x, w)) for k, f in bwd.items()}, 3 * gflop,
          spec["repeats"])


WORKERS = {"dots": _dots, "gpt-fwd": _gpt_fwd, "gpt-train": _gpt_train, "p2-fwd": _p2_fwd, "p2-train": _p2_train,
           "p2-net": _p2_net, "p2-conv": _p2_conv}


def worker(spec: dict) -> None:
    import jax
    import jaxlib
    import numpy as np

    print(json.dumps({"meta": {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "numpy": np.__version__,
                               "devices": str(jax.devices()), "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
                               "cpus": len(os.sched_getaffinity(0))}}), flush=True)
    out = _Rows()
    for part in spec["parts"]:
        WORKERS[part](spec, out)


# ----------------------------------------------------------------------------------------- driver
def run_worker(python: str, flag_set: str, spec: dict, log) -> tuple[dict, list[dict]]:
    env = dict(os.environ)
    fs = dict(FLAG_SETS[flag_set])
    cpu = fs.pop("_TASKSET", None)
    env.update(fs)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [python, str(Path(__file__).resolve()), "--worker", json.dumps(spec)]
    if cpu is not None:
        cmd = ["taskset", "-c", cpu] + cmd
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
    print(f"# {python} [{flag_set}] done in {time.time() - t0:.0f} s", file=log, flush=True)
    if p.returncode:
        tail = (err.strip().splitlines() or ["?"])[-1]
        rows.append({"part": "worker", "case": "exit", "form": str(p.returncode), "error": tail[-200:]})
    return meta, rows


def baseline(part: str, case: str, base_py: str) -> tuple:
    """The cell a row's ratio is taken against (module docstring)."""
    if part == "dots":
        return (base_py, "default", part, case, "f32")
    if part == "gpt-fwd":
        return (base_py, "default", part, case.rsplit(" chunk", 1)[0] + " chunk 16", "f32")
    if part == "gpt-train":
        return (base_py, "default", part, case.rsplit(" micro", 1)[0] + " micro 32", "bf16-out")
    return (base_py, "default", part, case, "float32")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--python", action="append", help="interpreter(s) to compare; the first is the baseline "
                    "(default: this one)")
    ap.add_argument("--parts", nargs="+", default=["dots", "gpt-fwd", "gpt-train", "p2-fwd", "p2-train"], choices=PARTS)
    ap.add_argument("--models", nargs="+", default=["2l64", "2M"], choices=list(MODELS))
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--flags", nargs="+", default=["default"], choices=list(FLAG_SETS))
    ap.add_argument("--chunks", nargs="+", type=int, default=[16, 64])
    ap.add_argument("--micros", nargs="+", type=int, default=[32])
    ap.add_argument("--n-seqs", type=int, default=256, help="sequences per MAPF-GPT forward call")
    ap.add_argument("--batch", type=int, default=64, help="samples per MAPF-GPT train step")
    ap.add_argument("--p2-batch", type=int, default=256, help="agents per PRIMAL2 forward call")
    ap.add_argument("--p2-lanes", default="32x1", help="PRIMAL2 lane groups AGENTSxLANES[,...]")
    ap.add_argument("--p2-chunk-len", type=int, default=16)
    ap.add_argument("--p2-world", type=int, default=40, help="synthetic lanes: maze world size")
    ap.add_argument("--p2-data", help="PRIMAL2 lanes from this data-primal2 dataset's first episodes")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", help="also write all rows here")
    args = ap.parse_args(argv)
    if args.worker:
        worker(json.loads(args.worker))
        return 0
    for name in ("repeats", "rounds", "n_seqs", "batch", "p2_batch", "p2_chunk_len", "p2_world"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if any(c < 1 for c in args.chunks + args.micros):
        raise ValueError("--chunks / --micros must be positive")
    if any(args.batch % m for m in args.micros):
        raise ValueError(f"--batch {args.batch} must be a multiple of every --micros {args.micros}")
    if args.p2_data and not Path(args.p2_data).is_dir():
        raise ValueError(f"--p2-data {args.p2_data} is not a directory")
    pythons = args.python or [sys.executable]
    for py in pythons:
        if not Path(py).exists():
            raise ValueError(f"--python {py} does not exist")
    spec = {k: getattr(args, k) for k in ("parts", "models", "variants", "chunks", "micros", "n_seqs", "batch",
                                          "p2_batch", "p2_lanes", "p2_chunk_len", "p2_world", "p2_data", "repeats")}
    # the baseline cells must be in the grid
    if "gpt-fwd" in args.parts:
        spec["variants"] = sorted(set(spec["variants"]) | {"f32"}, key=VARIANTS.index)
        spec["chunks"] = sorted(set(spec["chunks"]) | {16})
    if "gpt-train" in args.parts:
        spec["variants"] = sorted(set(spec["variants"]) | {"bf16-out"}, key=VARIANTS.index)
        spec["micros"] = sorted(set(spec["micros"]) | {32})
    flags = ["default"] + [f for f in args.flags if f != "default"]
    print(_timing.provenance("network", f"stacks {pythons}, flags {flags}, {args.rounds} rounds x {args.repeats} repeats"))
    print(f"# spec {json.dumps(spec)}")
    cells: dict[tuple, list[float]] = {}
    cpu_cells: dict[tuple, list[float]] = {}
    errors: dict[tuple, str] = {}
    stacks = {}
    for _ in range(args.rounds):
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
    order = PARTS + ("worker",)
    print("\n| part | case | stack | flags | form | unit | wall | x base | per CPU-s | x base |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    keys = sorted(set(med) | set(errors), key=lambda k: (order.index(k[2]), k[3], pythons.index(k[0]), flags.index(k[1]), k[4]))
    for k in keys:
        py, fl, part, case, form = k
        label = f"jax {stacks.get(py, {}).get('jax', '?')}"
        if k in errors:
            print(f"| {part} | {case} | {label} | {fl} | {form} | | error: {errors[k]} | | | |")
            continue
        bk = baseline(part, case, base_py)
        unit = UNITS.get(part, "")
        print(f"| {part} | {case} | {label} | {fl} | {form} | {unit} | {med[k]:.1f} | {_timing.ratio(med[k], med.get(bk), '{:.2f}')} "
              f"| {cmed[k]:.1f} | {_timing.ratio(cmed[k], cmed.get(bk), '{:.2f}')} |")
    print(f"\n# baselines ({base_py}, flags default): dots -> f32; gpt-fwd -> f32 chunk 16; gpt-train -> bf16-out micro 32; "
          "p2-* -> float32")
    if args.json:
        Path(args.json).write_text(json.dumps({"spec": spec, "stacks": stacks, "median": [list(k) + [v, cmed[k]] for k, v in med.items()],
                                               "errors": [list(k) + [v] for k, v in errors.items()]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
