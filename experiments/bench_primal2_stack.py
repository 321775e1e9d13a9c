"""PRIMAL2 on this CPU: float32 vs bfloat16 compute, in one run, ratios against float32 (issue 15).

    python experiments/bench_primal2_stack.py [--what train,net,forward,conv] [--repeats 5]
        [--lanes 32x1] [--chunk-len 16] [--batch 256] [--data DATA_DIR]

Measured, each for ``dtype`` float32 and bfloat16 (``network.py``: bf16 x bf16 -> f32 dots):

* ``train``: the trainer's own jitted step (``primal2_trainer.make_train_step``: replay the chunk in
  JAX, observe, forward + backward + Nadam) at ``--lanes`` / ``--chunk-len`` (default 32x1, T=16:
  512 agent-steps a step). Lanes hold a synthetic PRIMAL2 maze episode (``primal2_data.episode_instance``,
  world 40, random moves as plans and labels), restored before every timed call so each call
  replays the same chunk; ``--data`` uses the first episodes of a data-primal2 dataset instead.
* ``net``: the network's part of that step alone (loss, gradient, Nadam update on fixed inputs).
* ``forward``: ``network_apply`` (one step, own LSTM state each) on ``--batch`` agents.
* ``conv``: one 3x3 128->128 conv on (512, 11, 11, 128) (the layers that hold ~80% of the FLOPs):
  XLA's float32 conv vs the bf16 dot form (``network._conv_bf16_f32``), forward and forward+backward.

Variants are interleaved (one call of each per repeat) after one warm-up call each (compilation
excluded); medians over ``--repeats``. Wall seconds and process CPU seconds (``time.process_time``,
XLA's threads included) per call: on a shared machine the CPU-second number is the one to compare.
Prints one JSON line per measurement and a summary with ratios (float32 time / variant time).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import numpy as np

import _machine


def _median_times(fns: dict, repeats: int, prepare=None) -> dict:
    """fns: name -> zero-arg callable returning something to block on. -> name -> (wall, cpu) medians."""
    import jax

    for name, f in fns.items():  # compile + warm-up
        if prepare:
            prepare(name)
        jax.block_until_ready(f())
    res = {k: [] for k in fns}
    for _ in range(repeats):
        for name, f in fns.items():
            if prepare:
                prepare(name)  # outside the timed region
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(f())
            res[name].append((time.perf_counter() - t0, time.process_time() - c0))
    return {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in res.items()}


def _synthetic_episode(n: int, world: int, seed: int = 0) -> dict:
    """A PRIMAL2 training-distribution maze instance with n agents, padded like the shards."""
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


def _lane_inputs(args, cfg):
    """-> (groups tuple of LaneState, actions, labels, valid tuples) for one chunk of every lane group."""
    import jax.numpy as jnp

    from steam_jax.train import primal2_trainer as tr

    if args.data:
        lanes = tr._Lanes(args.data, cfg)
        a, lb, v = lanes.next_batch()
        return tuple(lanes.states), tuple(map(jnp.asarray, a)), tuple(map(jnp.asarray, lb)), tuple(map(jnp.asarray, v))
    rng = np.random.default_rng(0)
    groups, acts, labs, vals = [], [], [], []
    for gi, (n, num) in enumerate(cfg.lanes):
        ep = _synthetic_episode(n, args.world, seed=gi)
        g = tr._empty_group_state(num, ep, cfg.replay_on_target)
        groups.append(g)
        acts.append(jnp.asarray(rng.integers(0, 5, (num, cfg.chunk_len, n)), jnp.int32))
        labs.append(jnp.asarray(rng.integers(0, 5, (num, cfg.chunk_len, n)), jnp.int32))
        vals.append(jnp.ones((num, cfg.chunk_len), bool))
    return tuple(groups), tuple(acts), tuple(labs), tuple(vals)


def _copy(tree):
    import jax
    import jax.numpy as jnp

    return jax.tree_util.tree_map(jnp.copy, tree)


DTYPES = ("float32", "bfloat16")


def bench_train(args, out):
    import jax

    from steam_jax.policies.primal2.network import init_params
    from steam_jax.train import primal2_trainer as tr
    from steam_jax.train.cli import parse_lanes as _lanes

    base = tr.Primal2TrainConfig(lanes=_lanes(args.lanes), chunk_len=args.chunk_len)
    groups0, acts, labs, vals = _lane_inputs(args, base)
    state, fns, last = {}, {}, {}
    for dt in DTYPES:
        cfg = tr.Primal2TrainConfig(lanes=base.lanes, chunk_len=base.chunk_len, dtype=dt)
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
        state[dt]["groups"] = _copy(groups0)  # every call replays the same chunk

    t = _median_times(fns, args.repeats, prepare)
    for dt in DTYPES:
        n = float(last[dt]["valid"])
        out.append({"what": "train", "dtype": dt, "lanes": args.lanes, "chunk_len": args.chunk_len, "samples": n,
                    "wall_s": round(t[dt][0], 3), "cpu_s": round(t[dt][1], 3),
                    "samples_per_s": round(n / t[dt][0], 1), "samples_per_cpu_s": round(n / t[dt][1], 1),
                    "last_loss": round(float(last[dt]["loss"]), 4)})
        print(json.dumps(out[-1]), flush=True)


def bench_net(args, out):
    """Loss + gradient + Nadam on the chunk's observations (computed once), without the replay."""
    import jax
    import jax.numpy as jnp
    import optax

    from steam_jax.policies.primal2.network import init_params
    from steam_jax.train import primal2_trainer as tr
    from steam_jax.train.cli import parse_lanes as _lanes

    base = tr.Primal2TrainConfig(lanes=_lanes(args.lanes), chunk_len=args.chunk_len)
    groups0, acts, labs, vals = _lane_inputs(args, base)
    _, maps, vecs, lab, mask, carry0 = jax.jit(lambda g, a, l, v: tr._sequences(base.replay_on_target, g, a, l, v))(
        groups0, acts, labs, vals)
    fns, state = {}, {}
    for dt in DTYPES:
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
    t = _median_times(fns, args.repeats)
    n = float(jnp.sum(mask))
    for dt in DTYPES:
        out.append({"what": "net", "dtype": dt, "samples": n, "wall_s": round(t[dt][0], 3), "cpu_s": round(t[dt][1], 3),
                    "samples_per_s": round(n / t[dt][0], 1), "samples_per_cpu_s": round(n / t[dt][1], 1)})
        print(json.dumps(out[-1]), flush=True)


def bench_forward(args, out):
    import jax
    import jax.numpy as jnp

    from steam_jax.policies.primal2.network import init_params, network_apply, zero_carry

    p = init_params(jax.random.PRNGKey(0))
    b = args.batch
    rng = np.random.default_rng(1)
    maps = jnp.asarray(rng.integers(0, 2, (b, 11, 11, 11)), jnp.float32)
    vec = jnp.asarray(rng.normal(size=(b, 3)), jnp.float32)
    carry = zero_carry(b)
    fns = {dt: (lambda dt=dt: network_apply(p, maps, vec, carry, dtype=dt)[0]) for dt in DTYPES}
    t = _median_times(fns, args.repeats)
    for dt in DTYPES:
        out.append({"what": "forward", "dtype": dt, "batch": b, "wall_s": round(t[dt][0], 4), "cpu_s": round(t[dt][1], 4),
                    "agent_steps_per_s": round(b / t[dt][0], 1), "agent_steps_per_cpu_s": round(b / t[dt][1], 1)})
        print(json.dumps(out[-1]), flush=True)


def bench_conv(args, out):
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
    jf = {k: jax.jit(c) for k, c in convs.items()}
    jg = {k: jax.jit(jax.grad(lambda x, w, c=c: jnp.sum(c(x, w) * t_), argnums=(0, 1))) for k, c in convs.items()}
    flop = 2 * 512 * 121 * 9 * 128 * 128
    for what, fs, mult in (("conv_fwd", jf, 1), ("conv_fwd_bwd", jg, 3)):
        t = _median_times({k: (lambda f=f: f(x, w)) for k, f in fs.items()}, args.repeats)
        for dt in DTYPES:
            out.append({"what": what, "dtype": dt, "wall_s": round(t[dt][0], 4), "cpu_s": round(t[dt][1], 4),
                        "gflop_per_cpu_s": round(mult * flop / t[dt][1] / 1e9, 1)})
            print(json.dumps(out[-1]), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--what", default="train,net,forward,conv")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--lanes", default="32x1")
    ap.add_argument("--chunk-len", type=int, default=16)
    ap.add_argument("--world", type=int, default=40, help="synthetic lanes: maze world size")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--data", help="use a data-primal2 dataset's first episodes for the lanes")
    args = ap.parse_args()
    whats = args.what.split(",")
    bad = [w for w in whats if w not in ("train", "net", "forward", "conv")]
    if bad or args.repeats < 1:
        raise SystemExit(f"bad --what {bad} (choose from train,net,forward,conv) or --repeats {args.repeats}")
    import jax

    print(json.dumps({"jax": jax.__version__, "python": platform.python_version(), "cpu": _machine.cpu(),
                      "load_avg": [round(x, 2) for x in os.getloadavg()],
                      "date": time.strftime("%Y-%m-%d %H:%M"), "repeats": args.repeats}), flush=True)
    out = []
    for w in whats:
        {"train": bench_train, "net": bench_net, "forward": bench_forward, "conv": bench_conv}[w](args, out)
    print(f"\nsummary (jax {jax.__version__}; ratio = float32 time / bfloat16 time, > 1: bf16 faster)")
    for what in dict.fromkeys(r["what"] for r in out):  # in measured order
        rr = {r["dtype"]: r for r in out if r["what"] == what}
        f, b = rr["float32"], rr["bfloat16"]
        print(f"  {what:13s} f32 wall {f['wall_s']:8.3f}s cpu {f['cpu_s']:8.3f}s | bf16 wall {b['wall_s']:8.3f}s "
              f"cpu {b['cpu_s']:8.3f}s | ratio wall {f['wall_s'] / b['wall_s']:.2f}x cpu {f['cpu_s'] / b['cpu_s']:.2f}x")
    print(json.dumps({"load_avg_end": [round(x, 2) for x in os.getloadavg()]}), flush=True)


if __name__ == "__main__":
    main()
