"""Train-step throughput of MAPF-GPT sizes on this machine (the model-size choice in docs/training.md).

    nice -n 10 python experiments/bench_train_step.py [--batch 64 --micro 32 --dtype bfloat16]

Random tokens/labels; one jitted step (grad accumulation over micro-batches, AdamW); reports the
mean of 3 steps after compilation. Ratios are against the first --shapes entry (default: the official
2M size) measured in the same run.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import _machine

from steam_jax.policies.mapf_gpt.model import init_params
from steam_jax.train.trainer import TrainConfig, make_optimizer, make_train_step


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--micro", type=int, default=32)
    ap.add_argument("--dtype", default="bfloat16")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--shapes", default="5x5x160,3x4x128,2x4x128",
                    help="LAYERSxHEADSxWIDTH list; the first is the ratios' baseline (default: 2M first)")
    args = ap.parse_args()
    parts = [s.split("x") for s in args.shapes.split(",")]
    if not all(len(p) == 3 and all(v.isdigit() and int(v) >= 1 for v in p) for p in parts):
        ap.error(f"--shapes: expected e.g. 5x5x160,2x2x64, got {args.shapes!r}")
    shapes = [tuple(int(v) for v in p) for p in parts]
    print(f"# bench_train_step {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {_machine.describe()}; "
          f"jax {jax.__version__}, batch {args.batch}, micro {args.micro}, {args.dtype}")
    base = None
    for layers, heads, width in shapes:
        cfg = TrainConfig(n_layer=layers, n_head=heads, n_embd=width, batch_size=args.batch,
                          micro_batch=args.micro, dtype=args.dtype)
        params = init_params(cfg.model_config(), jax.random.PRNGKey(0))
        opt_state = make_optimizer(cfg).init(params)
        step = make_train_step(cfg)
        a = cfg.accum_steps
        rng = np.random.default_rng(0)
        tok = jnp.asarray(rng.integers(0, 67, (a, args.micro, 256)).astype(np.int8))
        lab = jnp.asarray(rng.integers(0, 5, (a, args.micro)).astype(np.int8))
        params, opt_state, m = step(params, opt_state, tok, lab)
        jax.block_until_ready(m)
        t0 = time.time()
        for _ in range(args.steps):
            params, opt_state, m = step(params, opt_state, tok, lab)
        jax.block_until_ready(m)
        dt = (time.time() - t0) / args.steps
        base = base or dt
        print(f"{layers}L/{heads}H/{width}: {cfg.model_config().num_params():,} params, {dt:.2f} s/step, "
              f"{args.batch / dt * 3600:,.0f} samples/h, speed x{base / dt:.2f} vs {shapes[0][0]}L/{shapes[0][1]}H/{shapes[0][2]}")


if __name__ == "__main__":
    main()
