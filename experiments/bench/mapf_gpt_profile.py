"""Where one MAPF-GPT policy step spends its time on this CPU, from XLA's own profiler.

    python experiments/bench/mapf_gpt_profile.py [--configs 2M 6M] [--batch 256] [--chunk 8] [--calls 2]
                                                 [--curve 4 8 16 32] [--curve-batch 64] [--episodes 8] [--agents 32]

Forward: ``model.apply``'s compiled program (the ``lax.map`` over chunks of ``--chunk`` sequences,
``--batch`` sequences, random official-init weights) runs ``--calls`` times under ``jax.profiler``;
every thunk XLA:CPU executed is attributed to a part of the network through the ``op_name`` metadata
of the HLO instructions it ran (its fusion's ops): embedding, LayerNorm, qkv matmul, layout copies
(transposes XLA did not fuse into a dot), attention core (q.k, softmax, p.v; XLA fuses them into one
kernel), attention c_proj, residual adds, c_fc, GELU, MLP c_proj, head, and the rest (loop
bookkeeping). ``lax.map`` overhead is the call's wall time outside every thunk. Trace durations are
wall time inside each thunk; on a shared machine they are scaled by the traced calls' process CPU
time over their wall time (one factor for all parts), so the column is CPU-ms. FLOPs are analytic
(``mapf_gpt_vs_torch.forward_flops``); the peak is ``--peak-gflops`` (default: one core, AVX2, 2 FMA
units x 8 float32 lanes x 2 FLOP x a 3.5 GHz boost clock) and, beside it, what a 2048^2 float32 XLA
matmul reaches in the same run (the attainable rate).

Then the ``lax.map`` chunk-size curve at ``--curve-batch`` sequences (sequences per CPU-second, each size
against the others, ``_timing.measure``), and the tokenizer's parts on ``--episodes`` mazes x
``--agents`` agents, each jitted alone and vmapped over the episodes: window crops with the
cost-to-go normalisation, greedy bits, neighbour selection (the sort), the whole tokenizer, and the
BFS fields it reads.
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys

import _hlo
import _timing
from mapf_gpt_vs_torch import forward_flops, grid_configs

# one core, AVX2: 2 FMA units x 8 float32 lanes x 2 FLOP per cycle at 3.5 GHz, the boost clock of the
# AMD EPYC (Zen 3) VM; /proc/cpuinfo reports the nominal 2.45 GHz, which a 2048^2 GEMM beats
DEFAULT_PEAK_GFLOPS = 3.5 * 32

# part of the network -> the analytic FLOP entry of forward_flops it runs
PARTS = ("embedding (+ layer-0 table gather)", "LayerNorm", "qkv matmul", "layout copies", "attention core (q.k, softmax, p.v)",
         "attention c_proj", "residual adds", "MLP c_fc", "GELU", "MLP c_proj", "head", "other thunks")
PART_FLOPS = {"qkv matmul": ("qkv",), "attention core (q.k, softmax, p.v)": ("q.k", "p.v"),
              "attention c_proj": ("c_proj",), "MLP c_fc": ("mlp_fc",), "MLP c_proj": ("mlp_proj",),
              "head": ("head",)}


def classify(hlo: str) -> dict:
    """Thunk name -> part, for every instruction of the compiled module (fusions by what they hold)."""
    comps, _ = _hlo.parse(hlo)

    def content(ins, depth=0):
        ops, names = set(), set()
        m = re.search(r"op_name=\"([^\"]+)\"", ins.attrs)
        if m:
            names.add(m.group(1))
        for called in _hlo.called(ins.attrs, "calls"):
            if depth < 3 and called in comps:
                for sub in comps[called]:
                    ops.add(sub.op)
                    o, n = content(sub, depth + 1)
                    ops |= o
                    names |= n
        return ops, names

    def part(opcode, ops, names):
        ops = ops | {opcode}
        text = " ".join(names)
        if "dot" in ops:  # the last block's folded attention dots are all attention core
            for key, p in (("c_attn", "qkv matmul"), ("attn/c_proj", "attention c_proj"), ("mlp/c_fc", "MLP c_fc"),
                           ("mlp/c_proj", "MLP c_proj"), ("bd,vd->bv", "head"),
                           ("attn/", "attention core (q.k, softmax, p.v)")):
                if key in text:
                    return p
        if "erf" in ops:
            return "GELU"
        if "exponential" in ops:
            return "attention core (q.k, softmax, p.v)"
        if "ln_" in text:
            return "LayerNorm"
        if ops & {"transpose", "copy"} and "attn/" in text:
            return "layout copies"
        if "gather" in ops or "wte" in text:
            return "embedding (+ layer-0 table gather)"
        if re.search(r"h_\d+/add", text):
            return "residual adds"
        return "other thunks"

    out = {}
    for instrs in comps.values():
        for ins in instrs:
            if ins.op in ("parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while"):
                continue
            out[ins.name] = part(ins.op, *content(ins))
    return out


def gemm_gflops(rounds: int) -> float:
    """GFLOP per CPU-second of a 2048^2 float32 XLA matmul (the attainable dense rate here)."""
    import jax
    import jax.numpy as jnp

    n = 2048
    a = jnp.ones((n, n), jnp.float32)
    f = jax.jit(lambda a: a @ a)
    t = _timing.measure({"gemm": lambda: f(a)}, rounds, warmup=1)
    return 2 * n ** 3 / t["gemm"].cpu / 1e9


def profile_forward(name, a, gemm):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from steam_jax.policies.mapf_gpt import get_config, init_params
    from steam_jax.policies.mapf_gpt import model as gpt

    cfg = get_config(name)
    fl = forward_flops(cfg, a.batch)
    params = init_params(cfg, jax.random.PRNGKey(0))
    toks = jnp.asarray(np.random.default_rng(1).integers(0, cfg.vocab_size, (a.batch, cfg.block_size)), jnp.int32)
    fn = jax.jit(lambda p, x: gpt.apply(cfg, p, x, chunk_size=a.chunk, dtype=a.dtype))
    hlo = fn.lower(params, toks).compile().as_text()
    ms, wall, cpu, _ = _timing.profile_parts(fn, (params, toks), a.calls, classify(hlo))
    scale = cpu / wall  # the CPU share the traced calls got
    per_seq = {k: v * scale / a.batch for k, v in ms.items()}
    per_seq["lax.map and launch (outside every thunk)"] = max(wall * 1e3 - sum(ms.values()), 0.0) * scale / a.batch
    total = cpu * 1e3 / a.batch
    print(f"\n## MAPF-GPT-{name} ({cfg.n_layer} layers, {cfg.n_head} heads, {cfg.n_embd} wide), {a.dtype}: "
          f"{fl['total'] / 1e6:.0f} MFLOP per sequence; {a.batch} sequences in chunks of "
          f"{gpt.resolve_chunk_size(a.chunk)}, {a.calls} traced calls, CPU/wall {scale:.2f}")
    print("| part | CPU-ms per sequence | share | MFLOP per sequence | GFLOP/s | of peak | of GEMM |")
    print("|---|---|---|---|---|---|---|")
    for p in (*PARTS, "lax.map and launch (outside every thunk)"):
        v = per_seq.get(p, 0.0)
        f = sum(fl[k] for k in PART_FLOPS.get(p, ()))
        g = f / v / 1e6 if f and v else None
        cols = (f"{f / 1e6:.0f}", f"{g:.1f}", f"{g / a.peak_gflops:.0%}", f"{g / gemm:.0%}") if g else ("",) * 4
        print(f"| {p} | {v:.3f} | {v / total:.1%} | " + " | ".join(cols) + " |")
    g = fl["total"] / total / 1e6
    print(f"| **whole forward** | **{total:.3f}** | 100 % | {fl['total'] / 1e6:.0f} | {g:.1f} | "
          f"{g / a.peak_gflops:.0%} | {g / gemm:.0%} |", flush=True)

    n, flc = a.curve_batch, forward_flops(cfg, a.curve_batch)["total"]
    toks = toks[:n] if n <= a.batch else jnp.tile(toks, (-(-n // a.batch), 1))[:n]
    curve = {c: jax.jit(lambda p, x, c=c: gpt.apply(cfg, p, x, chunk_size=c, dtype=a.dtype)) for c in a.curve}
    tc = _timing.measure({c: (lambda f=f: f(params, toks)) for c, f in curve.items()}, a.rounds, warmup=1)
    base = tc[a.curve[0]]
    print(f"\n| chunk ({n} sequences, lax.map) | sequences per CPU-s (median) | best round | GFLOP/s | "
          f"vs chunk {a.curve[0]} (median of per-round ratios) |")
    print("|---|---|---|---|---|")
    for c in a.curve:
        r = statistics.median(b / x for b, x in zip(base.cpus, tc[c].cpus))
        print(f"| {c} | {n / tc[c].cpu:.1f} | {n / tc[c].cpu_min:.1f} | {n * flc / tc[c].cpu / 1e9:.1f} | {r:.3f} |",
              flush=True)


def profile_tokenizer(a):
    import jax
    import jax.numpy as jnp

    from steam_jax import cost2go, pogema_bridge, tasks
    from steam_jax.policies.mapf_gpt import tokenizer as tk

    batch = tasks.batch_tasks([pogema_bridge.task_from_grid_config(gc)
                               for gc in grid_configs(a.episodes, a.agents, 8)])
    obst = jnp.asarray(batch.obstacles, bool)
    pos, goals = jnp.asarray(batch.starts, jnp.int32), jnp.asarray(batch.goals[:, :, 0], jnp.int32)
    fields = jax.jit(jax.vmap(cost2go.distance_fields))(obst, goals)
    hist = jnp.full(pos.shape[:2] + (tk.NUM_HISTORY,), -1, jnp.int32)
    active = jnp.ones(pos.shape[:2], bool)
    parts = {
        "window crops + cost-to-go normalisation (121 tokens)": (tk.cost2go_window_tokens, (obst, pos, fields)),
        "greedy bits": (tk.greedy_tokens, (obst, pos, fields)),
        "neighbour selection (sort by distance)": (lambda o, p, a_: tk.select_neighbours(o, p, a_, "inference"),
                                                   (obst, pos, active)),
        "whole tokenizer (256 tokens)": (lambda o, p, g, f, h, a_: tk._tokenize(o, p, g, f, h, a_, "inference"),
                                         (obst, pos, goals, fields, hist, active)),
        "cost-to-go fields (BFS per agent; once per episode with fixed goals)": (cost2go.distance_fields,
                                                                                (obst, goals)),
    }
    fns = {k: (lambda f=jax.jit(jax.vmap(f)), args=args: f(*args)) for k, (f, args) in parts.items()}
    t = _timing.measure(fns, a.rounds, warmup=1)
    n = a.episodes * a.agents
    print(f"\n| tokenizer part, {a.episodes} mazes x {a.agents} agents | CPU-ms per call (median) | per agent ms |")
    print("|---|---|---|")
    for k in fns:
        print(f"| {k} | {t[k].cpu * 1e3:.2f} | {t[k].cpu * 1e3 / n:.4f} |", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", nargs="+", default=["2M", "6M"])
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--batch", type=int, default=256, help="sequences per traced forward (8 mazes x 32 agents)")
    ap.add_argument("--curve-batch", type=int, default=64, help="sequences per forward of the chunk curve")
    ap.add_argument("--chunk", type=int, default=None, help="sequences per chunk (default: the model's)")
    ap.add_argument("--calls", type=int, default=2, help="traced forward calls")
    ap.add_argument("--curve", type=int, nargs="+", default=[4, 8, 16, 32])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--agents", type=int, default=32)
    ap.add_argument("--peak-gflops", type=float, default=DEFAULT_PEAK_GFLOPS)
    a = ap.parse_args(argv)
    for k in ("batch", "curve_batch", "chunk", "calls", "rounds", "episodes", "agents", "curve"):
        v = getattr(a, k)
        if v is not None and min(v if isinstance(v, list) else [v]) < 1:
            ap.error(f"--{k} must be >= 1, got {v}")
    from steam_jax.policies.mapf_gpt import get_config

    for name in a.configs:
        try:
            get_config(name)
        except ValueError as e:
            ap.error(str(e))
    print(_timing.provenance("mapf_gpt_profile", f"{a.batch} sequences per forward, {a.calls} traced calls, "
                             f"tokenizer {a.episodes} x {a.agents}, {a.rounds} rounds; peak "
                             f"{a.peak_gflops:.1f} GFLOP/s assumed"), flush=True)
    gemm = gemm_gflops(a.rounds)
    print(f"# 2048^2 float32 XLA matmul: {gemm:.1f} GFLOP per CPU-second ({gemm / a.peak_gflops:.0%} of the peak)")
    for name in a.configs:
        profile_forward(name, a, gemm)
    profile_tokenizer(a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
