"""Env-step throughput on *distinct* tasks: steam_jax.env against pogema 1.4.0, measured in one run.

    python experiments/bench/env_step.py                       # 64 agents, 64x64 d=0.3, 256 tasks, soft/nothing
    python experiments/bench/env_step.py --alt OLD_ENV.py      # also time another env.py, interleaved
    python experiments/bench/env_step.py --ablate              # + rng_only / no_collide / no_chains
    python experiments/bench/env_step.py --collision priority --on-target finish
    python experiments/bench/env_step.py --host-devices 2      # + the same jit sharded over 2 CPU devices

Every episode has its own pogema task (``GridConfig(seed=i)``: its own map, starts and goals; nothing
tiled). The JAX side is one jit of ``vmap`` over episodes of a ``lax.scan`` over steps, and the random
actions are drawn inside that loop (one draw per step and episode, ``--draw``, see ``draw_actions``),
so their cost is counted. pogema steps the first ``--pogema-tasks`` of the same tasks with uniform
random actions for the same number of steps (both ``env.step``, which also builds observations, and
``move_agents`` alone): the baseline of every ratio. JAX, the ``--alt`` modules and pogema are timed by
``_timing.measure`` (first call apart, then ``--repeats`` interleaved rounds, medians).

``--host-devices K`` splits the CPU into K XLA host devices (``--xla_force_host_platform_device_count``,
set before jax is imported) and adds a row with the episode axis sharded over them, the layout
``steam-jax eval --devices all`` uses (and one per ``--alt`` module, so A/Bs hold on that layout too); its final
states are checked equal to the one-device run.

Agent-steps/s = episodes x steps x agents / seconds.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
import warnings


def _host_devices_from_argv(argv):
    """--host-devices K has to reach XLA before jax is imported."""
    for i, a in enumerate(argv):
        if a == "--host-devices" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--host-devices="):
            return a.split("=", 1)[1]
    return None


_HD = _host_devices_from_argv(sys.argv[1:])
if _HD is not None and _HD.isdigit() and int(_HD) > 1:
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        raise SystemExit("--host-devices: XLA_FLAGS already sets xla_force_host_platform_device_count")
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={_HD}").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

warnings.filterwarnings("ignore")

import _timing  # noqa: E402
from steam_jax import env as E  # noqa: E402
from steam_jax import pogema_bridge as B  # noqa: E402


def load_env_module(path):
    """An env.py from another path (e.g. a saved pre-optimisation copy), as its own module."""
    spec = importlib.util.spec_from_file_location(f"alt_env_{abs(hash(path))}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def make_tasks(args):
    from pogema import GridConfig

    out, seed = [], 0
    while len(out) < args.episodes:
        gc = GridConfig(size=args.size, density=args.density, num_agents=args.agents, seed=seed,
                        collision_system=args.collision, on_target=args.on_target,
                        max_episode_steps=args.steps, obs_radius=5)
        seed += 1
        try:
            out.append((gc, B.task_from_grid_config(gc)))
        except OverflowError:  # pogema could not place the agents on this map
            continue
    return out


def _lowbias32(x):
    """A 32-bit integer hash (Wellons' lowbias32): good avalanche, a handful of fused integer ops."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def draw_actions(key, shape, how):
    """Uniform actions 0..4 of ``shape`` from ``key`` (a jax.random key; for 'hash' a (seed, draw index)
    uint32 pair).

    'bits16' (default): 16 jax.random bits per agent mapped to floor(u * 5 / 2^16) (Lemire's
    multiply-shift; one action has probability 13108/65536 instead of 13107/65536), ~3x cheaper than
    'randint' (jax.random.randint, exactly uniform). On CPU each jax.random call is a rolled 5-round
    threefry loop of small ops, still ~15% of a step; 'hash' (a counter-based integer hash of
    seed, step and agent, same mapping) shows the env step with almost no RNG cost. ``--chunk K``
    draws K steps' actions per call instead (same stream kind, K times fewer calls).
    """
    if how == "randint":
        return jax.random.randint(key, shape, 0, 5, jnp.int32)
    if how == "hash":
        seed, t = key[0], key[1]
        size = int(np.prod(shape))
        ctr = t * jnp.uint32(size) + jnp.arange(size, dtype=jnp.uint32).reshape(shape)
        u = _lowbias32(seed ^ _lowbias32(ctr)) >> 16
    else:
        u = jax.random.bits(key, shape, jnp.uint16)
    return (u.astype(jnp.int32) * 5) >> 16


def _step_keys(key, steps, how):
    """Per-step keys for ``draw_actions``."""
    if how == "hash":
        seed = jax.random.bits(key, (), jnp.uint32)
        return jnp.stack([jnp.full((steps,), seed), jnp.arange(steps, dtype=jnp.uint32)], axis=1)
    return jax.random.split(key, steps)


def make_runner(env_mod, config, n, steps, variant="full", draw="bits16", chunk=1):
    """jit(vmap(episode)): reset, then ``steps`` steps with actions drawn in the loop (``draw_actions``,
    one draw per step, or per ``chunk`` steps: an outer scan over chunks around an inner one over steps).

    ``variant`` (ablations, timing only; results are not POGEMA-exact except for 'full'):
      full       the real step;
      rng_only   only the action draws and a trivial carry (the floor of this harness);
      no_collide the step with collisions ignored (every mover moves);
      no_chains  soft only: swap check + lowest-index claim, no 'blocked by a stayer' resolution.
    """
    shape = (n,) if chunk == 1 else (chunk, n)
    if variant == "rng_only":
        def episode(task, key):
            def body(c, k):
                return c + draw_actions(k, shape, draw).reshape(-1, n).sum(0), None
            c, _ = jax.lax.scan(body, jnp.zeros((n,), jnp.int32), _step_keys(key, steps // chunk, draw))
            return c
        return jax.jit(jax.vmap(episode))

    def env_step(st, a):
        return env_mod.step(config, st, a)[0], None

    def episode(task, key):
        state = env_mod.reset(config, task)

        def body(st, k):
            a = draw_actions(k, shape, draw)
            return env_step(st, a) if chunk == 1 else (jax.lax.scan(env_step, st, a)[0], None)

        final, _ = jax.lax.scan(body, state, _step_keys(key, steps // chunk, draw))
        return final.replace(obstacles=None, goal_queue=None)

    return jax.jit(jax.vmap(episode))


class _Patched:
    """Context manager: temporarily replace parts of an env module while a runner is traced (ablations)."""

    def __init__(self, mod, variant):
        self.mod, self.variant, self.saved = mod, variant, {}

    def __enter__(self):
        m = self.mod
        if self.variant == "no_collide":  # the grid is still built, the rule is "every mover moves"
            patch = {k: (lambda free_t, t_flat, p_flat, active, *rest: active & free_t)
                     for k in ("_move_soft", "_move_priority", "_move_block_both")}
        else:  # no_chains: soft without its last stage (stayer chains)
            patch = {"_resolve_stayer_chains": lambda mover, has_j, j: mover}
        self.saved = {k: getattr(m, k) for k in patch}
        for k, v in patch.items():
            setattr(m, k, v)
        return self

    def __exit__(self, *exc):
        for k, v in self.saved.items():
            setattr(self.mod, k, v)


def pogema_runners(gcs, steps, rng):
    """Zero-argument pogema loops over the given tasks, for ``_timing.measure``: ``env.step`` (which
    also builds observations) and ``move_agents`` alone; ``prepare`` makes fresh envs and actions
    outside the timed region."""
    state = {}

    def prepare(name):
        if name.startswith("pogema"):
            state["envs"] = [B.make_pogema_env(gc) for gc in gcs]
            state["acts"] = [rng.integers(0, 5, size=(steps, gc.num_agents)) for gc in gcs]

    def step():
        for env, acts in zip(state["envs"], state["acts"]):
            for t in range(steps):
                env.step(list(acts[t]))

    def move():
        for env, acts in zip(state["envs"], state["acts"]):
            u = env.unwrapped
            for t in range(steps):
                u.move_agents(list(acts[t]))

    return {"pogema step": step, "pogema move_agents": move}, prepare, steps * sum(gc.num_agents for gc in gcs)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, default=64)
    p.add_argument("--size", type=int, default=64, help="square map side")
    p.add_argument("--density", type=float, default=0.3)
    p.add_argument("--episodes", type=int, default=256, help="distinct tasks, one per episode")
    p.add_argument("--steps", type=int, default=128, help="steps per episode (= max_episode_steps)")
    p.add_argument("--collision", default="soft", choices=E.COLLISION_SYSTEMS)
    p.add_argument("--on-target", default="nothing", choices=E.ON_TARGET_MODES)
    p.add_argument("--pogema-tasks", type=int, default=8, help="how many of the tasks pogema steps")
    p.add_argument("--repeats", type=int, default=5, help="interleaved rounds; medians are reported")
    p.add_argument("--alt", action="append", default=[], help="path of another env.py to time too")
    p.add_argument("--chunk", type=int, default=1, help="steps per action draw (must divide --steps)")
    p.add_argument("--ablate", action="store_true", help="also time rng_only / no_collide / no_chains")
    p.add_argument("--no-pogema", action="store_true")
    p.add_argument("--host-devices", type=int, default=1,
                   help="also time the run sharded over this many XLA CPU devices (episodes must divide)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--draw", default="bits16", choices=("bits16", "randint", "hash"),
                   help="how actions are drawn in the loop (see draw_actions)")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.steps < 1 or args.repeats < 1 or args.pogema_tasks > args.episodes:
        raise ValueError("need episodes, steps, repeats >= 1 and pogema-tasks <= episodes")
    if args.host_devices < 1 or args.episodes % args.host_devices:
        raise ValueError(f"--host-devices must be >= 1 and divide --episodes={args.episodes}, got {args.host_devices}")
    if args.host_devices > 1 and len(jax.devices()) != args.host_devices:
        raise ValueError(f"--host-devices {args.host_devices}: jax sees {len(jax.devices())} devices "
                         f"({jax.default_backend()}); it is meant for the CPU backend")
    if args.chunk < 1 or args.steps % args.chunk:
        raise ValueError(f"--chunk must be >= 1 and divide --steps={args.steps}, got {args.chunk}")

    print(_timing.provenance("env_step", f"{args.episodes} distinct tasks {args.size}x{args.size} d={args.density}, "
                             f"N={args.agents}, {args.steps} steps, {args.collision}/{args.on_target}, actions "
                             f"{args.draw} every {args.chunk} step(s), {args.repeats} rounds"))
    t0 = time.perf_counter()
    pairs = make_tasks(args)
    print(f"# tasks made in {time.perf_counter() - t0:.1f} s")
    tasks = jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.stack(xs)), *[t for _, t in pairs])
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)
    config = E.EnvConfig(collision_system=args.collision, on_target=args.on_target,
                         max_episode_steps=args.steps)
    n = args.agents

    runners = {"steam_jax": make_runner(E, config, n, args.steps, draw=args.draw, chunk=args.chunk)}
    for path in args.alt:
        mod = load_env_module(path)
        runners[f"alt:{path}"] = make_runner(mod, mod.EnvConfig(**vars(config)), n, args.steps, draw=args.draw,
                                             chunk=args.chunk)
    if args.ablate:
        runners["rng_only"] = make_runner(E, config, n, args.steps, "rng_only", args.draw, args.chunk)
        for v in ("no_collide", "no_chains"):
            if v == "no_chains" and (args.collision != "soft" or not hasattr(E, "_resolve_stayer_chains")):
                continue
            with _Patched(E, v):  # patched only while tracing/compiling
                f = make_runner(E, config, n, args.steps, v, args.draw, args.chunk)
                t0 = time.perf_counter()
                jax.block_until_ready(f(tasks, keys))
            runners[v] = (f, time.perf_counter() - t0)
    inputs = {name: (tasks, keys) for name in runners}
    if args.host_devices > 1:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        sharding = NamedSharding(Mesh(np.array(jax.devices()), ("episodes",)), PartitionSpec("episodes"))
        sharded_inputs = jax.device_put((tasks, keys), sharding)
        for base in ["steam_jax"] + [f"alt:{path}" for path in args.alt]:  # --alt A/Bs on the same layout
            name = f"{base}, {args.host_devices} host devices"
            runners[name] = runners[base]
            inputs[name] = sharded_inputs
    compile_s = {name: f[1] for name, f in runners.items() if isinstance(f, tuple)}  # ablations: compiled above
    runners = {name: (f[0] if isinstance(f, tuple) else f) for name, f in runners.items()}

    fns = {name: (lambda f=f, xs=inputs[name]: f(*xs)) for name, f in runners.items()}
    prepare = None
    if not args.no_pogema:
        pg, prepare, pg_steps = pogema_runners([gc for gc, _ in pairs[:args.pogema_tasks]], args.steps,
                                               np.random.default_rng(args.seed))
        fns.update(pg)

    def progress(r, t):
        print(f"# round {r}: " + ", ".join(f"{k} {v.walls[-1]:.3f}s (cpu {v.cpus[-1]:.3f})" for k, v in t.items()), flush=True)

    t = _timing.measure(fns, args.repeats, prepare=prepare, on_round=progress)
    if args.host_devices > 1:
        sharded = f"steam_jax, {args.host_devices} host devices"
        one, many = runners["steam_jax"](tasks, keys), runners[sharded](*inputs[sharded])
        for x, y in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(many)):
            if not np.array_equal(np.asarray(x), np.asarray(y)):
                raise AssertionError("the sharded run's final states differ from the one-device run")
    agent_steps = args.episodes * args.steps * n
    print("Medians over rounds; 'wall' = elapsed time, 'cpu' = this process's CPU time (steadier when shared).")
    print("")
    print("| variant | wall s | agent-steps/s (wall) | x pogema step (wall) | agent-steps/s (cpu) "
          "| x pogema step (cpu) | x pogema move_agents (cpu) | compile+1st s |")
    print("|---|---|---|---|---|---|---|---|")
    nan = float("nan")
    pf_w, pf_c = (pg_steps / t["pogema step"].wall, pg_steps / t["pogema step"].cpu) if not args.no_pogema else (nan, nan)
    pm_w, pm_c = (pg_steps / t["pogema move_agents"].wall, pg_steps / t["pogema move_agents"].cpu) if not args.no_pogema else (nan, nan)
    for name in runners:
        rw, rc = agent_steps / t[name].wall, agent_steps / t[name].cpu
        print(f"| {name} | {t[name].wall:.3f} | {rw:,.0f} | {rw / pf_w:,.0f}x | {rc:,.0f} | {rc / pf_c:,.0f}x "
              f"| {rc / pm_c:,.0f}x | {compile_s.get(name, t[name].compile_s):.1f} |")
    if not args.no_pogema:
        print(f"| pogema 1.4.0 env.step ({args.pogema_tasks} tasks) | | {pf_w:,.0f} | 1x | {pf_c:,.0f} | 1x | | |")
        print(f"| pogema 1.4.0 move_agents only | | {pm_w:,.0f} | | {pm_c:,.0f} | | 1x | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
