"""Per-step cost of STEAM against the bare policy, measured in the same run (CPU).

Each timing is one jitted single-episode rollout (``runner.rollout``: policy + env step inside one
``lax.while_loop``), run once to compile and then ``--repeats`` times, interleaved with the other
variants of the same row; per-step time = MIN wall / steps (the machine is shared, so the minimum
is the least disturbed run). Because updates happen every ``update_interval`` steps, the per-step STEAM time is amortised.

Usage:
  python experiments/bench_steam.py [--quick] [--no-gpt] [--repeats 3]

Sections: (1) greedy at 64 / 96 agents on 20x20 random maps and 192 agents on the warehouse;
(2) MAPF-GPT-2M with random weights (if steam_jax.policies.mapf_gpt exists) on the same cells, short
episodes (MAPF-GPT is ~1 s per step on this CPU); (3) STEAM cost vs agents (16..256, random 32x32 map) and
(4) vs the congestion-point buffer K (warehouse, 192 agents) with the number of points found.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from functools import partial

import jax
import jax.numpy as jnp

from steam_jax import env, maps, runner
from steam_jax.evaluation import EpisodeSpec, task_for_spec
from steam_jax.policies.greedy import make_greedy_policy
from steam_jax.steam import SteamConfig, wrap


def _compiled(env_cfg, policy, task):
    fn = jax.jit(partial(runner.rollout, env_cfg, policy))
    key = jax.random.PRNGKey(0)
    out = fn(policy.params, task, key)
    jax.block_until_ready(out.metrics)

    def run():
        t0 = time.perf_counter()
        o = fn(policy.params, task, key)
        jax.block_until_ready(o.metrics)
        return time.perf_counter() - t0

    return run, out


def time_pair(env_cfg, policies, task, repeats):
    """Per-step wall time of each policy: runs interleaved, MIN over repeats (robust to a shared CPU)."""
    runs, outs = zip(*[_compiled(env_cfg, p, task) for p in policies])
    ts = [[] for _ in policies]
    for _ in range(repeats):
        for k, r in enumerate(runs):
            ts[k].append(r())
    steps = float(outs[0].metrics["steps"])
    return [min(t) / steps for t in ts], outs


def zero_policy():
    """Logits 0 (STEAM's own cost = wrap(zero) - zero)."""
    from steam_jax.policies.base import Policy, stateless_init

    def apply(params, state, obs, key):
        return jnp.zeros((obs.positions.shape[0], 5), jnp.float32), state

    return Policy(init=stateless_init, apply=apply, params={}, name="zero")


def cells(quick):
    rnd = {"random-20x20": maps.random_map(0, 20, 20, 0.2)}
    wh = maps.benchmark_maps("warehouse")
    out = [("random-20x20", rnd["random-20x20"], 64), ("random-20x20", rnd["random-20x20"], 96),
           ("warehouse", wh["wfi_warehouse"], 192)]
    return out[:1] + out[2:] if quick else out


def task(map_str, n, env_cfg, seed=0):
    return task_for_spec(EpisodeSpec("m", map_str, n, seed), env_cfg)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-gpt", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=128)
    ap.add_argument("--gpt-steps", type=int, default=10)
    ap.add_argument("--gpt-repeats", type=int, default=2)
    args = ap.parse_args()
    print(f"# bench_steam  {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}  {platform.processor() or platform.machine()}"
          f"  cpus={os.cpu_count()}  jax={jax.__version__}  backend={jax.default_backend()}  loadavg={os.getloadavg()}")
    cfg = SteamConfig()
    greedy = make_greedy_policy()
    env_cfg = env.EnvConfig(max_episode_steps=args.steps)

    print("\n## greedy (argmax), per env step, STEAM defaults (H=16, K=128, every 5 steps); min of interleaved repeats")
    print("| map | agents | base ms/step | STEAM ms/step | ratio | STEAM extra ms/step |")
    print("|---|---|---|---|---|---|")
    extra_by_cell = {}
    for name, m, n in cells(args.quick):
        t = task(m, n, env_cfg)
        (b, s), _ = time_pair(env_cfg, [greedy, wrap(greedy, cfg)], t, args.repeats)
        extra_by_cell[(name, n)] = s - b
        print(f"| {name} | {n} | {b*1e3:.3f} | {s*1e3:.3f} | {s/b:.1f}x | {(s-b)*1e3:.3f} |", flush=True)

    if not args.no_gpt:
        try:
            from steam_jax.policies import mapf_gpt  # bench script only: STEAM itself never imports it
        except ImportError:
            mapf_gpt = None
        if mapf_gpt is not None:
            gcfg = mapf_gpt.get_config("2M")
            gpt = mapf_gpt.make_mapf_gpt_policy(gcfg, mapf_gpt.init_params(gcfg, jax.random.PRNGKey(0)))
            genv = env.EnvConfig(max_episode_steps=args.gpt_steps)
            zero = zero_policy()
            print(f"\n## MAPF-GPT-2M (random weights), {args.gpt_steps}-step episodes (2 STEAM updates), min of interleaved repeats")
            print("STEAM's own cost is also measured on a zero-logit inner policy over the same episode "
                  "(direct GPT vs GPT+STEAM differences are within this CPU's load noise).")
            print("| map | agents | GPT ms/step | GPT+STEAM ms/step | direct overhead | STEAM alone ms/step | STEAM alone / GPT step |")
            print("|---|---|---|---|---|---|---|")
            for name, m, n in cells(args.quick):
                t = task(m, n, genv)
                (b, s), _ = time_pair(genv, [gpt, wrap(gpt, cfg)], t, args.gpt_repeats)
                (z, zs), _ = time_pair(genv, [zero, wrap(zero, cfg)], t, args.repeats)
                print(f"| {name} | {n} | {b*1e3:.1f} | {s*1e3:.1f} | {100*(s/b-1):+.1f}% | {(zs-z)*1e3:.2f} | "
                      f"{100*(zs-z)/b:.2f}% |", flush=True)

    wh = maps.benchmark_maps("warehouse")["wfi_warehouse"]
    big = maps.random_map(1, 32, 32, 0.2)  # the warehouse cannot place 256 agents
    print("\n## STEAM cost vs agents (greedy, random 32x32 map, density 0.2, per env step)")
    print("| agents | base ms/step | STEAM ms/step | extra ms/step | points found / update (mean) | unpaired / update | overflow / update |")
    print("|---|---|---|---|---|---|---|")
    for n in ([16, 64, 192] if args.quick else [16, 32, 64, 128, 192, 256]):
        t = task(big, n, env_cfg)
        (b, s), outs = time_pair(env_cfg, [greedy, wrap(greedy, cfg)], t, args.repeats)
        d = outs[1].policy_state.diag
        nu = max(int(d.num_updates), 1)
        print(f"| {n} | {b*1e3:.3f} | {s*1e3:.3f} | {(s-b)*1e3:.3f} | {int(d.total_points)/nu:.1f} | {int(d.total_unpaired)/nu:.2f} | {int(d.total_overflow)/nu:.1f} |", flush=True)

    print("\n## STEAM cost vs congestion-point buffer K (greedy, warehouse, 192 agents)")
    print("| K | STEAM ms/step | points found / update | kept / update |")
    print("|---|---|---|---|")
    t = task(wh, 192, env_cfg)
    ks = [32, 128, 512] if args.quick else [16, 32, 64, 128, 256, 512]
    times, outs = time_pair(env_cfg, [wrap(greedy, SteamConfig(max_points=k)) for k in ks], t, args.repeats)
    for k, s, out in zip(ks, times, outs):
        d = out.policy_state.diag
        nu = max(int(d.num_updates), 1)
        found = int(d.total_points) / nu
        print(f"| {k} | {s*1e3:.3f} | {found:.1f} | {found - (int(d.total_overflow) + int(d.total_unpaired))/nu:.1f} |", flush=True)


if __name__ == "__main__":
    main()
