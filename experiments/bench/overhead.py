"""Per-step cost of STEAM and of the shields against the policies they wrap, measured in the same run (CPU).

    python experiments/bench/overhead.py [--parts steam,gpt,agents,k,shield] [--quick] [--repeats 3]

Parts:

* ``steam``: greedy, bare and + STEAM (paper defaults), at 64 / 96 agents on 20x20 random maps and 192
  agents on the warehouse; one jitted single-episode rollout (``runner.rollout``: policy + env step
  inside one ``lax.while_loop``) per variant; per-step time = least disturbed of the interleaved
  repeats / steps. STEAM updates every ``update_interval`` steps, so its per-step time is amortised.
* ``gpt``: the same for MAPF-GPT-2M with random weights (weights do not change the time), short
  episodes; STEAM's own cost is measured on a zero-logit inner policy over the same episode, since
  GPT vs GPT + STEAM differ by less than a loaded CPU's noise.
* ``agents``: STEAM's cost vs agents (16..256, random 32x32 map), with the points found per update.
* ``k``: STEAM's cost vs the congestion-point buffer K (warehouse, 192 agents).
* ``shield``: CS-PIBT and the stall escape on the warehouse (64 and 192 agents), on the state after
  ``--warmup-steps`` steps of greedy + CS-PIBT (congested, so priority inheritance pushes), against
  greedy's and MAPF-GPT-2M's forward pass; medians of ``--shield-repeats``.

All timings go through ``_timing.measure`` (first call apart, then interleaved rounds); every ratio is
against the bare policy measured in the same run.
"""

from __future__ import annotations

import argparse
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

import _timing
from steam_jax import cost2go, env, maps, runner, tasks
from steam_jax.evaluation import EpisodeSpec, task_for_spec
from steam_jax.policies.base import select_actions
from steam_jax.policies.greedy import make_greedy_policy
from steam_jax.runner import observation
from steam_jax.shields import apply_filters, init_filters, make_cs_pibt, make_stall_escape
from steam_jax.steam import SteamConfig, wrap

PARTS = ("steam", "gpt", "agents", "k", "shield")


def time_pair(env_cfg, policies, task, repeats):
    """Per-step wall time of each policy's rollout (least disturbed of the interleaved repeats) and
    each rollout's output."""
    key = jax.random.PRNGKey(0)
    fns = [jax.jit(partial(runner.rollout, env_cfg, p)) for p in policies]
    outs = [f(p.params, task, key) for f, p in zip(fns, policies)]
    t = _timing.measure({i: (lambda f=f, p=p: f(p.params, task, key).metrics) for i, (f, p) in
                         enumerate(zip(fns, policies))}, repeats)
    steps = float(outs[0].metrics["steps"])
    return [t[i].wall_min / steps for i in range(len(policies))], outs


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


def steam_parts(args):
    cfg = SteamConfig(episode_steps=args.steps, **_timing.STEAM_WORK)  # STEAM's horizon is the episode's
    greedy = make_greedy_policy()
    env_cfg = env.EnvConfig(max_episode_steps=args.steps)

    if "steam" in args.parts:
        print("\n## greedy (argmax), per env step, STEAM defaults (H=16, K=128, every 5 steps); min of interleaved repeats")
        print("| map | agents | base ms/step | STEAM ms/step | ratio | STEAM extra ms/step |")
        print("|---|---|---|---|---|---|")
        for name, m, n in cells(args.quick):
            t = task(m, n, env_cfg)
            (b, s), _ = time_pair(env_cfg, [greedy, wrap(greedy, cfg)], t, args.repeats)
            print(f"| {name} | {n} | {b*1e3:.3f} | {s*1e3:.3f} | {s/b:.1f}x | {(s-b)*1e3:.3f} |", flush=True)

    if "gpt" in args.parts:
        from steam_jax.policies import mapf_gpt  # bench script only: STEAM itself never imports it

        gcfg = mapf_gpt.get_config("2M")
        gpt = mapf_gpt.make_mapf_gpt_policy(gcfg, mapf_gpt.init_params(gcfg, jax.random.PRNGKey(0)))
        genv = env.EnvConfig(max_episode_steps=args.gpt_steps)
        zero = zero_policy()
        gcfg_steam = SteamConfig(episode_steps=args.gpt_steps, **_timing.STEAM_WORK)
        print(f"\n## MAPF-GPT-2M (random weights), {args.gpt_steps}-step episodes, min of interleaved repeats")
        print("STEAM's own cost is also measured on a zero-logit inner policy over the same episode "
              "(direct GPT vs GPT+STEAM differences are within a loaded CPU's noise).")
        print("| map | agents | GPT ms/step | GPT+STEAM ms/step | direct overhead | STEAM alone ms/step | STEAM alone / GPT step |")
        print("|---|---|---|---|---|---|---|")
        for name, m, n in cells(args.quick):
            t = task(m, n, genv)
            (b, s), _ = time_pair(genv, [gpt, wrap(gpt, gcfg_steam)], t, args.gpt_repeats)
            (z, zs), _ = time_pair(genv, [zero, wrap(zero, gcfg_steam)], t, args.repeats)
            print(f"| {name} | {n} | {b*1e3:.1f} | {s*1e3:.1f} | {100*(s/b-1):+.1f}% | {(zs-z)*1e3:.2f} | "
                  f"{100*(zs-z)/b:.2f}% |", flush=True)

    if "agents" in args.parts:
        big = maps.random_map(1, 32, 32, 0.2)  # the warehouse cannot place 256 agents
        print("\n## STEAM cost vs agents (greedy, random 32x32 map, density 0.2, per env step)")
        print("| agents | base ms/step | STEAM ms/step | ratio | extra ms/step | points found / update (mean) "
              "| unpaired / update | overflow / update |")
        print("|---|---|---|---|---|---|---|---|")
        for n in ([16, 64, 192] if args.quick else [16, 32, 64, 128, 192, 256]):
            t = task(big, n, env_cfg)
            (b, s), outs = time_pair(env_cfg, [greedy, wrap(greedy, cfg)], t, args.repeats)
            d = outs[1].policy_state.diag
            nu = max(int(d.num_updates), 1)
            print(f"| {n} | {b*1e3:.3f} | {s*1e3:.3f} | {s/b:.1f}x | {(s-b)*1e3:.3f} | {int(d.total_points)/nu:.1f} | "
                  f"{int(d.total_unpaired)/nu:.2f} | {int(d.total_overflow)/nu:.1f} |", flush=True)

    if "k" in args.parts:
        wh = maps.benchmark_maps("warehouse")["wfi_warehouse"]
        print("\n## STEAM cost vs congestion-point buffer K (greedy, warehouse, 192 agents)")
        print("| K | STEAM ms/step | x K=128 | points found / update | kept / update |")
        print("|---|---|---|---|---|")
        t = task(wh, 192, env_cfg)
        ks = [32, 128, 512] if args.quick else [16, 32, 64, 128, 256, 512]
        pols = [wrap(greedy, SteamConfig(episode_steps=args.steps, **{**_timing.STEAM_WORK, "max_points": k})) for k in ks]
        times, outs = time_pair(env_cfg, pols, t, args.repeats)
        base = times[ks.index(128)]
        for k, s, out in zip(ks, times, outs):
            d = out.policy_state.diag
            nu = max(int(d.num_updates), 1)
            found = int(d.total_points) / nu
            print(f"| {k} | {s*1e3:.3f} | {s / base:.2f} | {found:.1f} | "
                  f"{found - (int(d.total_overflow) + int(d.total_unpaired))/nu:.1f} |", flush=True)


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


def shield_part(args):
    spec = maps.parse_map(maps.warehouse_map())
    print(f"\n## CS-PIBT and the stall escape; map warehouse {spec.obstacles.shape}, soft collisions, scene after "
          f"{args.warmup_steps} steps of greedy+CS-PIBT, median of {args.shield_repeats}")

    greedy = make_greedy_policy()
    gpt = None
    if not args.no_gpt:
        from steam_jax.policies import mapf_gpt

        gpt = mapf_gpt.make_mapf_gpt_policy("2M", mapf_gpt.init_params("2M", jax.random.PRNGKey(0)))

    shield = make_cs_pibt("soft")
    stall = make_stall_escape(3)

    rows = []
    for n in args.agents:
        for batch in args.batch:
            obs = _scene(spec, n, batch, args.warmup_steps, args.seed)
            key = jax.random.split(jax.random.PRNGKey(1), batch)
            def v(f):
                return jax.jit(jax.vmap(f))

            def g_logits(obs, k):
                return greedy.apply(greedy.params, (), obs, k)[0]

            logits = v(g_logits)(obs, key)
            acts = jax.vmap(lambda lg, k: select_actions(lg, k, "argmax"))(logits, key)
            fs = jax.vmap(lambda o: shield.init(shield.params, o, None))(obs)
            ss = jax.vmap(lambda o: stall.init(stall.params, o, None))(obs)

            def sh(fs, obs, lg, a, k):
                return shield.apply(shield.params, fs, obs, lg, a, k)

            def st(ss, obs, lg, a, k):
                return stall.apply(stall.params, ss, obs, lg, a, k)

            def g_plus(fs, obs, k):
                lg = g_logits(obs, k)
                return shield.apply(shield.params, fs, obs, lg, select_actions(lg, k, "argmax"), k)

            g_j, sh_j, st_j, gp_j = v(lambda o, k: select_actions(g_logits(o, k), k, "argmax")), v(sh), v(st), v(g_plus)
            t = _timing.measure({"greedy": lambda: g_j(obs, key), "shield": lambda: sh_j(fs, obs, logits, acts, key),
                                 "stall": lambda: st_j(ss, obs, logits, acts, key), "greedy_shield": lambda: gp_j(fs, obs, key)},
                                args.shield_repeats)
            t_g, t_sh, t_st, t_gp = (1e3 * t[k].wall for k in ("greedy", "shield", "stall", "greedy_shield"))
            c_sh = t["shield"].compile_s
            _, fs2 = sh_j(fs, obs, logits, acts, key)
            iters = float(np.mean(np.asarray(fs2.last_iterations)))
            changed = float(np.mean(np.asarray(fs2.num_overrides)))
            row = dict(n=n, batch=batch, greedy=t_g, shield=t_sh, stall=t_st, greedy_shield=t_gp, iters=iters,
                       changed=changed, compile=c_sh)
            if gpt is not None and batch == 1:  # MAPF-GPT on CPU takes seconds per step: one episode only
                hist = jax.vmap(lambda o, k: gpt.init(gpt.params, o, k))(obs, key)
                f = jax.jit(jax.vmap(lambda h, o, k: gpt.apply(gpt.params, h, o, k)[0]))
                row["gpt"] = 1e3 * _timing.measure({"gpt": lambda: f(hist, obs, key)}, 3)["gpt"].wall
            rows.append(row)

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



def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated, from {PARTS}")
    ap.add_argument("--quick", action="store_true", help="fewer cells, agent counts and buffer sizes")
    ap.add_argument("--no-gpt", action="store_true", help="skip MAPF-GPT-2M (the 'gpt' part and the shield's GPT column)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=128)
    ap.add_argument("--gpt-steps", type=int, default=10)
    ap.add_argument("--gpt-repeats", type=int, default=2)
    ap.add_argument("--agents", type=int, nargs="+", default=[64, 192], help="shield part")
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 8], help="shield part: episodes per call")
    ap.add_argument("--shield-repeats", type=int, default=20)
    ap.add_argument("--warmup-steps", type=int, default=16, help="shield part: steps before the timed scene")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    args.parts = [p for p in args.parts.split(",") if p]
    if bad := [p for p in args.parts if p not in PARTS]:
        ap.error(f"unknown --parts {bad}; choose from {PARTS}")
    if args.no_gpt:
        args.parts = [p for p in args.parts if p != "gpt"]
    print(_timing.provenance("overhead", f"parts {','.join(args.parts)}"))
    steam_parts(args)
    if "shield" in args.parts:
        shield_part(args)


if __name__ == "__main__":
    main()
