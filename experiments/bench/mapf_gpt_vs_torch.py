"""MAPF-GPT policy speed on CPU: the Flax port against the official architecture in PyTorch with the
same weights (the baseline), plus one full environment step (tokenize + forward + env step) split by
stage.

    python experiments/bench/mapf_gpt_vs_torch.py [--config 2M] [--batches 64 256 2048] [--agents 64]

The PyTorch side is tests/torch_reference.py (the architecture of MAPF-GPT, Andreychuk et al. 2025,
github.com/CognitiveAISystems/MAPF-GPT, run in fp32 under torch.no_grad on the whole batch in one
forward, as the official inference does; needs the [convert] extra). Weights are random (official
init), converted with the project converter, so both compute the same logits; the script checks that
before timing. Timings: ``_timing.measure``, torch and Flax interleaved, the least disturbed of
``reps`` calls after the first (compile) call; batch 2048 runs once (it takes tens of seconds on 2 cores).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))

import _timing  # noqa: E402

from steam_jax import cost2go  # noqa: E402
from steam_jax.policies.mapf_gpt import get_config, make_mapf_gpt_policy  # noqa: E402
from steam_jax.policies.mapf_gpt import model as gpt  # noqa: E402
from steam_jax.policies.mapf_gpt.convert import state_dict_to_params, strip_prefix  # noqa: E402


def reps_for(batch):
    return 3 if batch <= 64 else 2 if batch <= 256 else 1


def bench_forward(cfg, batches, chunk_sizes, torch_threads):
    import torch
    import torch_reference as tr

    torch.set_num_threads(torch_threads)
    model = tr.make_model(cfg.n_layer, cfg.n_head, cfg.n_embd, seed=0)
    sd = strip_prefix({k: v.numpy() for k, v in tr.official_checkpoint(model)["model"].items()})
    params = jax.tree_util.tree_map(jnp.asarray, state_dict_to_params(sd, cfg))
    rng = np.random.default_rng(0)

    # correctness first (small batch)
    toks = rng.integers(0, 67, (8, 256)).astype(np.int32)
    with torch.no_grad():
        want = model(torch.from_numpy(toks).long()).numpy()
    got = np.asarray(gpt.apply(cfg, params, toks))
    print(f"# parity check (8 seqs): max |flax - torch| = {np.abs(got - want).max():.2e}")

    rows = []
    for b in batches:
        toks = rng.integers(0, 67, (b, 256)).astype(np.int32)
        reps = reps_for(b)
        tt, xt = torch.from_numpy(toks).long(), jnp.asarray(toks)

        def torch_fwd():
            with torch.no_grad():
                model(tt)

        fns = {"torch": torch_fwd}
        for c in chunk_sizes:
            compiled = jax.jit(lambda p, x, c=c: gpt.apply(cfg, p, x, chunk_size=c)).lower(params, xt).compile()
            fns[f"flax_c{c}"] = lambda compiled=compiled: compiled(params, xt)
        t = _timing.measure(fns, reps)
        t_torch = t["torch"].wall_min
        row = {"batch": b, "reps": reps, "torch_s": t_torch, **{f"{k}_s": v.wall_min for k, v in t.items() if k != "torch"}}
        rows.append(row)
        line = f"B={b:5d} reps={reps} torch {b / t_torch:7.1f} seq/s"
        for c in chunk_sizes:
            t = row[f"flax_c{c}_s"]
            line += f" | flax chunk {c}: {b / t:7.1f} seq/s (x{t_torch / t:.2f} vs torch)"
        print(line, flush=True)
    return rows, params


def bench_env_step(cfg, params, n_agents, chunk):
    try:
        from steam_jax import env as envmod
        from steam_jax.tasks import sample_task
    except ImportError as e:  # pragma: no cover
        print(f"# env not available ({e}): timing tokenize + forward only")
        envmod = None
    rng = np.random.default_rng(1)
    h = w = 32
    obstacles = rng.random((h, w)) < 0.2
    if envmod is not None:
        task = sample_task(jax.random.PRNGKey(0), obstacles, n_agents)
        env_cfg = envmod.EnvConfig()
        state = jax.jit(envmod.reset, static_argnums=0)(env_cfg, task)
        positions, goals, obs_j = state.positions, state.goals, state.obstacles
    else:
        free = np.argwhere(~obstacles)
        sel = free[rng.choice(len(free), 2 * n_agents, replace=False)]
        positions, goals, obs_j = jnp.asarray(sel[:n_agents]), jnp.asarray(sel[n_agents:]), jnp.asarray(obstacles)
    fields = jax.jit(cost2go.distance_fields)(obs_j, goals)
    hist = jnp.asarray(rng.integers(-1, 5, (n_agents, 5)), jnp.int32)
    from steam_jax.policies.mapf_gpt.tokenizer import _tokenize

    tok_j = jax.jit(lambda o, p, g, f, hh: _tokenize(o, p, g, f, hh, None, "inference"))
    fwd_j = jax.jit(lambda prm, t: gpt._forward_chunked(gpt.MapfGPT(cfg), prm, t, chunk)[:, :5])
    toks = tok_j(obs_j, positions, goals, fields, hist).block_until_ready()
    logits = fwd_j(params, toks).block_until_ready()
    t = _timing.measure({"tok": lambda: tok_j(obs_j, positions, goals, fields, hist), "fwd": lambda: fwd_j(params, toks)}, 3)
    t_tok, t_fwd = t["tok"].wall_min, t["fwd"].wall_min
    out = {"agents": n_agents, "map": f"{h}x{w} random 20%", "tokenize_s": t_tok, "forward_s": t_fwd}
    if envmod is not None:
        step_j = jax.jit(envmod.step, static_argnums=0)
        acts = jnp.argmax(logits, -1).astype(jnp.int32)
        out["env_step_s"] = _timing.measure({"step": lambda: step_j(env_cfg, state, acts)}, 5)["step"].wall_min
        # the fused path the runner uses: policy.apply + select + env.step in one jitted function
        pol = make_mapf_gpt_policy(cfg, params, chunk_size=chunk)
        from steam_jax.runner import observation

        def fused(prm, pst, st, last, key):
            o = observation(st, fields, last)
            lg, pst = pol.apply(prm, pst, o, key)
            a = jnp.argmax(lg, -1).astype(jnp.int32)
            st, _ = envmod.step(env_cfg, st, a)
            return st, pst, a

        fused_j = jax.jit(fused)
        pst = pol.init(pol.params, observation(state, fields, hist[:, 0]), None)
        key = jax.random.PRNGKey(0)
        out["fused_step_s"] = _timing.measure({"fused": lambda: fused_j(pol.params, pst, state, hist[:, 0], key)},
                                              3)["fused"].wall_min
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="2M")
    ap.add_argument("--batches", type=int, nargs="+", default=[64, 256, 2048])
    ap.add_argument("--chunks", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--agents", type=int, default=64)
    ap.add_argument("--torch-threads", type=int, default=os.cpu_count())
    args = ap.parse_args(argv)
    cfg = get_config(args.config)
    print(_timing.provenance("mapf_gpt_vs_torch", f"MAPF-GPT-{args.config} {cfg}"))
    try:
        import torch

        print(f"# torch {torch.__version__}, {args.torch_threads} threads")
        rows, params = bench_forward(cfg, args.batches, args.chunks, args.torch_threads)
    except ImportError:
        print("# torch not installed: Flax only")
        params = gpt.init_params(cfg, jax.random.PRNGKey(0))
        rows = []
    chunk = args.chunks[0]
    if rows:  # pick the faster chunk at the largest batch for the env step
        last = rows[-1]
        chunk = min(args.chunks, key=lambda c: last[f"flax_c{c}_s"])
    s = bench_env_step(cfg, params, args.agents, chunk)
    print(f"# env step, {s['agents']} agents on {s['map']}, chunk {chunk}:")
    print(f"  tokenize {s['tokenize_s'] * 1e3:8.2f} ms")
    print(f"  forward  {s['forward_s'] * 1e3:8.2f} ms")
    if "env_step_s" in s:
        total = s["tokenize_s"] + s["forward_s"] + s["env_step_s"]
        print(f"  env.step {s['env_step_s'] * 1e3:8.2f} ms")
        print(f"  sum      {total * 1e3:8.2f} ms  (tokenize {s['tokenize_s'] / total:.1%}, forward "
              f"{s['forward_s'] / total:.1%}, env {s['env_step_s'] / total:.1%})")
        print(f"  fused policy.apply+env.step in one jit: {s['fused_step_s'] * 1e3:8.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
