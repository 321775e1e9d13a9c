"""PRIMAL2 throughput on this machine: network forward, closed-loop rollout, imitation train step.

    python experiments/bench_primal2.py --data DATA_DIR [--what forward,rollout,train] [--repeats 3]

* forward: ``network_apply`` on B agents (one step, own LSTM state each), agent-steps/s;
* rollout: ``runner.make_batch_rollout_fn`` with the PRIMAL2 policy (observation + network + env)
  on ``--episodes`` PRIMAL2 mazes (world 40) with ``--agents`` agents for ``--steps`` steps, agent-steps/s;
* train: the trainer's jitted step (observations replayed in JAX, forward + backward + Nadam) at
  ``--lanes``/``--chunk-len``, valid agent-steps (samples) per second.

Compilation is excluded (one warm-up call each). Prints one JSON line per measurement, with wall
throughput and throughput per process CPU-second (XLA's threads included; on a shared machine the
wall number depends on the load, the CPU-second one much less).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import _machine


_CPU = {}


def _timed(fn, repeats):
    """Mean wall seconds per call after one warm-up call; the process CPU seconds per call go to _CPU."""
    import jax

    jax.block_until_ready(fn())  # compile + warm-up
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(repeats):
        jax.block_until_ready(fn())
    _CPU["last"] = (time.process_time() - c0) / repeats
    return (time.perf_counter() - t0) / repeats


def bench_forward(args):
    import jax
    import jax.numpy as jnp

    from steam_jax.policies.primal2.network import init_params, network_apply, zero_carry

    p = init_params(jax.random.PRNGKey(0))
    b = args.batch
    m = jax.random.uniform(jax.random.PRNGKey(1), (b, 11, 11, 11))
    v = jnp.ones((b, 3))
    for dt in ("float32", "bfloat16"):
        s = _timed(lambda: network_apply(p, m, v, zero_carry(b), dtype=dt), args.repeats)
        print(json.dumps({"what": "forward", "dtype": dt, "batch": b, "agent_steps_per_s": round(b / s, 1),
                          "agent_steps_per_cpu_s": round(b / _CPU["last"], 1)}), flush=True)


def bench_rollout(args):
    import jax

    from steam_jax import maps, runner, tasks
    from steam_jax.env import EnvConfig
    from steam_jax.policies.primal2.network import init_params
    from steam_jax.policies.primal2.policy import make_primal2_policy

    pol = make_primal2_policy(init_params(jax.random.PRNGKey(0)))
    ts = [tasks.sample_task(jax.random.PRNGKey(i), maps.parse_map(maps.primal2_maze_map(1_500_000 + i, 40, obstacle_density=0.5)),
                            args.agents) for i in range(args.episodes)]
    batch = tasks.batch_tasks(ts)
    cfg = EnvConfig(max_episode_steps=args.steps)
    fn = runner.make_batch_rollout_fn(cfg, pol)
    keys = jax.random.split(jax.random.PRNGKey(0), args.episodes)
    s = _timed(lambda: fn(pol.params, batch, keys).metrics, args.repeats)
    n = args.episodes * args.agents * args.steps
    print(json.dumps({"what": "rollout", "episodes": args.episodes, "agents": args.agents, "steps": args.steps,
                      "agent_steps_per_s": round(n / s, 1), "agent_steps_per_cpu_s": round(n / _CPU["last"], 1),
                      "ms_per_step_per_episode": round(1e3 * s / args.steps / args.episodes, 1)}),
          flush=True)


def bench_train(args):
    import jax
    import jax.numpy as jnp

    from steam_jax.policies.primal2.network import init_params
    from steam_jax.train import primal2_trainer as tr
    from steam_jax.train.cli import parse_lanes as _lanes

    cfg = tr.Primal2TrainConfig(lanes=_lanes(args.lanes), chunk_len=args.chunk_len, dtype=args.dtype)
    lanes = tr._Lanes(args.data, cfg)
    params = init_params(jax.random.PRNGKey(0))
    opt_state = tr.make_optimizer(cfg).init(params)
    step = tr.make_train_step(cfg)
    times, cpus, samples = [], [], []
    for i in range(args.repeats + 1):
        a, lb, v = lanes.next_batch()
        t0, c0 = time.perf_counter(), time.process_time()
        params, opt_state, st, m = step(params, opt_state, tuple(lanes.states), tuple(map(jnp.asarray, a)),
                                        tuple(map(jnp.asarray, lb)), tuple(map(jnp.asarray, v)))
        jax.block_until_ready(m)
        lanes.states = list(st)
        lanes.advance()
        if i:  # the first call compiles
            times.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
            samples.append(float(m["valid"]))
    print(json.dumps({"what": "train", "lanes": args.lanes, "chunk_len": args.chunk_len, "dtype": args.dtype,
                      "sequences": cfg.sequences_per_step, "s_per_step": round(sum(times) / len(times), 2),
                      "samples_per_s": round(sum(samples) / sum(times), 1),
                      "samples_per_cpu_s": round(sum(samples) / sum(cpus), 1)}), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--what", default="forward,rollout,train")
    ap.add_argument("--data", help="a data-primal2 dataset (for --what train)")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--agents", type=int, default=32)
    ap.add_argument("--steps", type=int, default=16)
    ap.add_argument("--lanes", default="8x2,16x1,32x1,64x1")
    ap.add_argument("--chunk-len", type=int, default=16)
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(json.dumps({"cpu": _machine.cpu(), "load_avg": os.getloadavg()}), flush=True)
    for w in args.what.split(","):
        {"forward": bench_forward, "rollout": bench_rollout, "train": bench_train}[w](args)


if __name__ == "__main__":
    main()
