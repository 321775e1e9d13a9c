"""Time per step of the CS-PIBT shield and the stall escape against the policies they wrap (CPU).

Map: the MAPF-GPT warehouse (``maps.warehouse_map()``, 33x46), 64 and 192 agents, soft collisions.
The scene timed is the state after ``--warmup-steps`` steps of greedy + CS-PIBT from a sampled task
(congested, so priority inheritance actually pushes). Every number is the median of ``--repeats``
calls of a jitted function (``block_until_ready``), after one compile call. Ratios are against the
policy's own forward pass measured in the same run.

    /work/venv/bin/python experiments/bench_shield.py [--agents 64 192] [--batch 1 8] [--no-gpt]
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from steam_jax import cost2go, env, maps, tasks
from steam_jax.policies.base import select_actions
from steam_jax.policies.greedy import make_greedy_policy
from steam_jax.runner import observation
from steam_jax.shields import apply_filters, init_filters, make_cs_pibt, make_stall_escape


def _time(fn, *args, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0  # first call: trace + compile + one run
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)) * 1e3, compile_s


def _scene(spec, n, batch, warmup_steps, seed):
    """Batched Observation after ``warmup_steps`` of greedy + CS-PIBT (soft)."""
    cfg = env.EnvConfig(collision_system="soft", on_target="nothing", max_episode_steps=128)
    greedy = make_greedy_policy()
    shield = (make_cs_pibt("soft"),)
    ts = [tasks.sample_task(jax.random.PRNGKey(seed + b), spec, n) for b in range(batch)]
    task = tasks.batch_tasks(ts)

    def run(task, key):
        state = env.reset(cfg, task)
        fields = cost2go.distance_fields(state.obstacles, state.goals)
        last = jnp.full((n,), -1, jnp.int32)
        fs = init_filters(shield, observation(state, fields, last))

        def body(carry, k):
            state, fs, last = carry
            obs = observation(state, fields, last)
            logits, _ = greedy.apply(greedy.params, (), obs, k)
            acts = select_actions(logits, k, "argmax")
            acts, fs = apply_filters(shield, None, fs, obs, logits, acts, k)
            state, _ = env.step(cfg, state, acts)
            return (state, fs, acts), None

        (state, fs, last), _ = jax.lax.scan(body, (state, fs, last), jax.random.split(key, warmup_steps))
        return observation(state, fields, last)

    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    return jax.jit(jax.vmap(run))(task, keys)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="+", default=[64, 192])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--warmup-steps", type=int, default=16)
    ap.add_argument("--no-gpt", action="store_true", help="skip MAPF-GPT-2M (random weights)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    spec = maps.parse_map(maps.warehouse_map())
    print(f"# bench_shield: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, jax {jax.__version__}, "
          f"{jax.devices()[0].platform}, {platform.processor() or platform.machine()}")
    print(f"# map warehouse {spec.obstacles.shape}, soft collisions, scene after {args.warmup_steps} steps "
          f"of greedy+CS-PIBT, median of {args.repeats}")

    greedy = make_greedy_policy()
    gpt = None
    if not args.no_gpt:
        try:
            from steam_jax.policies import mapf_gpt

            gpt = mapf_gpt.make_mapf_gpt_policy("2M", mapf_gpt.init_params("2M", jax.random.PRNGKey(0)))
        except Exception as e:  # the port may not exist in every checkout
            print(f"# MAPF-GPT skipped: {type(e).__name__}: {e}")

    shield = make_cs_pibt("soft")
    stall = make_stall_escape(3)

    rows = []
    for n in args.agents:
        for batch in args.batch:
            obs = _scene(spec, n, batch, args.warmup_steps, args.seed)
            key = jax.random.split(jax.random.PRNGKey(1), batch)
            v = lambda f: jax.jit(jax.vmap(f))  # noqa: E731

            def g_logits(obs, k):
                return greedy.apply(greedy.params, (), obs, k)[0]

            logits = v(g_logits)(obs, key)
            acts = jax.vmap(lambda lg, k: select_actions(lg, k, "argmax"))(logits, key)
            fs = jax.vmap(shield.init)(obs)
            ss = jax.vmap(stall.init)(obs)

            def sh(fs, obs, lg, a, k):
                return shield.apply(shield.params, fs, obs, lg, a, k)

            def st(ss, obs, lg, a, k):
                return stall.apply(stall.params, ss, obs, lg, a, k)

            def g_plus(fs, obs, k):
                lg = g_logits(obs, k)
                return shield.apply(shield.params, fs, obs, lg, select_actions(lg, k, "argmax"), k)

            t_g, _ = _time(v(lambda o, k: select_actions(g_logits(o, k), k, "argmax")), obs, key, repeats=args.repeats)
            t_sh, c_sh = _time(v(sh), fs, obs, logits, acts, key, repeats=args.repeats)
            t_st, _ = _time(v(st), ss, obs, logits, acts, key, repeats=args.repeats)
            t_gp, _ = _time(v(g_plus), fs, obs, key, repeats=args.repeats)
            _, fs2 = v(sh)(fs, obs, logits, acts, key)
            iters = float(np.mean(np.asarray(fs2.last_iterations)))
            changed = float(np.mean(np.asarray(fs2.num_overrides)))
            row = dict(n=n, batch=batch, greedy=t_g, shield=t_sh, stall=t_st, greedy_shield=t_gp, iters=iters,
                       changed=changed, compile=c_sh)
            if gpt is not None and batch == 1:  # MAPF-GPT on CPU takes seconds per step: one episode only
                hist = jax.vmap(lambda o, k: gpt.init(gpt.params, o, k))(obs, key)
                t_gpt, _ = _time(jax.jit(jax.vmap(lambda h, o, k: gpt.apply(gpt.params, h, o, k)[0])), hist, obs, key,
                                 repeats=3)
                row["gpt"] = t_gpt
            rows.append(row)
            print(row, flush=True)

    print()
    print("| agents | episodes | greedy ms | MAPF-GPT-2M ms | CS-PIBT ms | shield / greedy | shield / GPT | "
          "greedy+shield ms | stall escape ms | PIBT iterations (N + backtracks, bound 2N) | actions changed | "
          "shield compile s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        gpt_ms = f"{r['gpt']:.2f}" if "gpt" in r else "n/a"
        gpt_ratio = f"{r['shield'] / r['gpt']:.1e}" if "gpt" in r else "n/a"
        print(f"| {r['n']} | {r['batch']} | {r['greedy']:.3f} | {gpt_ms} | {r['shield']:.3f} | "
              f"{r['shield'] / r['greedy']:.1f}x | {gpt_ratio} | {r['greedy_shield']:.3f} | {r['stall']:.3f} | "
              f"{r['iters']:.0f} / {2 * r['n']} | {r['changed']:.1f} | {r['compile']:.1f} |")


if __name__ == "__main__":
    main()
