"""Environment throughput: pogema 1.4.0 vs steam_jax.env on the same tasks, plus BFS fields/s.

Also a bigger step-for-step parity run against pogema (``--parity N`` episodes).

    python experiments/bench_env.py                       # default benchmark (~3-5 min on 2 cores)
    python experiments/bench_env.py --parity 3000 --no-bench
    python experiments/bench_env.py --sizes 20 --batches 1,64 --steps 32   # quick

Agent-steps/s = episodes x steps x agents / seconds of stepping (no observation building on the JAX
side: the env has none; pogema's ``step`` always builds its observations, so its move-only time is
reported too). Random uniform actions, soft collisions, on_target='nothing', 64 agents.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
import warnings
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

warnings.filterwarnings("ignore")

from steam_jax import cost2go  # noqa: E402
from steam_jax import env as E  # noqa: E402
from steam_jax import metrics as M  # noqa: E402
from steam_jax import pogema_bridge as B  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def grid_configs(size, num_agents, count, density, steps, cs="soft", ot="nothing", obs="MAPF"):
    from pogema import GridConfig

    out, seed = [], 0
    while len(out) < count:
        gc = GridConfig(size=size, density=density, num_agents=num_agents, seed=seed, collision_system=cs,
                        on_target=ot, max_episode_steps=steps, obs_radius=5, observation_type=obs)
        seed += 1
        try:
            out.append((gc, B.task_from_grid_config(gc)))
        except OverflowError:
            continue
    return out


def time_pogema(gcs, steps, rng, max_seconds):
    """Full ``env.step`` and ``move_agents`` only, agent-steps/s (sequential episodes)."""
    full_t = move_t = 0.0
    agent_steps = 0
    for gc, _ in gcs:
        env = B.make_pogema_env(gc)
        acts = rng.integers(0, 5, size=(steps, gc.num_agents))
        t0 = time.perf_counter()
        for t in range(steps):
            env.step(list(acts[t]))
        full_t += time.perf_counter() - t0
        env = B.make_pogema_env(gc)
        u = env.unwrapped
        t0 = time.perf_counter()
        for t in range(steps):
            u.move_agents(list(acts[t]))
        move_t += time.perf_counter() - t0
        agent_steps += steps * gc.num_agents
        if full_t + move_t > max_seconds:
            break
    return agent_steps / full_t, agent_steps / move_t


@partial(jax.jit, static_argnums=0)
def _jax_run(config, tasks, actions):
    final, _ = jax.vmap(partial(_scan_final, config))(tasks, actions)
    return final.positions, jax.vmap(partial(M.episode_metrics, config))(final)


def _scan_final(config, task, actions):
    state = E.reset(config, task)

    def body(st, a):
        return E.step(config, st, a)[0], None

    return jax.lax.scan(body, state, actions)


def time_jax(config, tasks_list, batch, steps, reps=3):
    n = tasks_list[0].starts.shape[0]
    idx = [i % len(tasks_list) for i in range(batch)]
    tasks = jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.stack(xs)), *[tasks_list[i] for i in idx])
    actions = jax.random.randint(jax.random.PRNGKey(batch), (batch, steps, n), 0, 5, jnp.int32)
    t0 = time.perf_counter()
    jax.block_until_ready(_jax_run(config, tasks, actions))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(_jax_run(config, tasks, actions))
        best = min(best, time.perf_counter() - t0)
    return batch * steps * n / best, compile_s


def time_bfs(tasks_list, batch, reps=3):
    idx = [i % len(tasks_list) for i in range(batch)]
    obst = jnp.asarray(np.stack([tasks_list[i].obstacles for i in idx]))
    goals = jnp.asarray(np.stack([tasks_list[i].goals[:, 0] for i in idx]))
    f = jax.jit(jax.vmap(cost2go.distance_fields))
    jax.block_until_ready(f(obst, goals))
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(obst, goals))
        best = min(best, time.perf_counter() - t0)
    return batch * goals.shape[1] / best


def bench(args, lines):
    rng = np.random.default_rng(0)
    config = E.EnvConfig(collision_system=args.collision, on_target=args.on_target, max_episode_steps=args.steps)
    batches = [int(b) for b in args.batches.split(",")]
    lines.append(f"collision_system={args.collision}, on_target={args.on_target}, {args.steps} steps per episode, "
                 f"{args.tasks} distinct tasks tiled to the batch; best of 3 timed runs after compilation.")
    lines.append("")
    lines.append("| map | N | pogema step agent-steps/s | pogema move_agents only | batch | steam_jax agent-steps/s "
                 "| ratio vs pogema step | ratio vs move_agents | compile s |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    bfs_rows = []
    for size in [int(s) for s in args.sizes.split(",")]:
        gcs = grid_configs(size, args.agents, args.tasks, args.density, args.steps, args.collision, args.on_target)
        tasks = [t for _, t in gcs]
        pg_full, pg_move = time_pogema(gcs, args.steps, rng, args.pogema_seconds)
        for b in batches:
            jx, comp = time_jax(config, tasks, b, args.steps)
            row = (f"| {size}x{size} d={args.density} | {args.agents} | {pg_full:,.0f} | {pg_move:,.0f} | {b} | "
                   f"{jx:,.0f} | {jx / pg_full:,.1f}x | {jx / pg_move:,.1f}x | {comp:.1f} |")
            lines.append(row)
            print(row, flush=True)
        for b in [int(x) for x in args.bfs_batches.split(",")]:
            fps = time_bfs(tasks, b)
            bfs_rows.append(f"| {size}x{size} | {args.agents} | {b} | {fps:,.0f} |")
            print(bfs_rows[-1], flush=True)
    lines.append("")
    lines.append("BFS cost-to-go fields (`cost2go.distance_fields`, one field per agent, jit+vmap):")
    lines.append("")
    lines.append("| map | N fields per task | batch (tasks) | fields/s |")
    lines.append("|---|---|---|---|")
    lines.extend(bfs_rows)


def parity(num_episodes, lines, seed=12345):
    """Random GridConfigs, all 9 modes, step-for-step comparison with pogema (positions, goals, active,
    terminated, episode end, final metrics)."""
    from pogema import GridConfig

    rng = np.random.default_rng(seed)
    combos = [(cs, ot) for cs in E.COLLISION_SYSTEMS for ot in E.ON_TARGET_MODES]
    ok = {c: 0 for c in combos}
    tot = {c: 0 for c in combos}
    fails = []
    # group episodes by (combo, size, N, T) buckets so the JAX side runs batched and compiles rarely
    buckets = {}
    made = 0
    while made < num_episodes:
        combo = combos[made % len(combos)]
        size = int(rng.choice([8, 16, 20]))
        n = int(rng.choice({8: [3, 12], 16: [8, 40], 20: [100]}[size]))
        t = 32
        h, w = int(rng.integers(max(4, size - 4), size + 1)), int(rng.integers(max(4, size - 4), size + 1))
        gc = GridConfig(height=h, width=w, density=float(rng.uniform(0, 0.35)), num_agents=n,
                        seed=int(rng.integers(1 << 30)), collision_system=combo[0], on_target=combo[1],
                        max_episode_steps=t, obs_radius=int(rng.integers(1, 6)))
        try:
            task = B.task_from_grid_config(gc)
        except OverflowError:
            continue
        task = task.replace(obstacles=np.pad(task.obstacles, ((0, size - h), (0, size - w)), constant_values=True))
        acts = rng.integers(int(rng.integers(0, 2)), 5, size=(t, n)).astype(np.int32)
        buckets.setdefault((combo, size, n, t), []).append((gc, task, acts))
        made += 1
    t0 = time.perf_counter()
    for (combo, size, n, t), eps in sorted(buckets.items()):
        config = B.env_config_from_grid_config(eps[0][0])
        tasks = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *[e[1] for e in eps])
        acts = np.stack([e[2] for e in eps])
        final, traj = _vscan(config, tasks, acts)
        mj = jax.vmap(partial(M.episode_metrics, config))(final)
        traj = jax.tree_util.tree_map(np.asarray, traj)
        for i, (gc, _, a) in enumerate(eps):
            ref = B.replay_in_pogema(gc, a)
            s = ref["num_steps"]
            good = (ref["done"] and (traj["positions"][i, :s] == ref["positions"][1:]).all()
                    and (traj["goals"][i, :s] == ref["goals"][1:]).all()
                    and (traj["active"][i, :s] == ref["active"][1:]).all()
                    and (traj["terminated"][i, :s] == ref["terminated"]).all()
                    and traj["done"][i, s - 1] and not traj["done"][i, :s - 1].any()
                    and set(ref["metrics"]) == set(mj)
                    and all(abs(float(mj[k][i]) - v) <= 1e-6 * max(1.0, abs(v)) for k, v in ref["metrics"].items()))
            ok[combo] += bool(good)
            tot[combo] += 1
            if not good:
                fails.append(f"{combo} seed={gc.seed} size={gc.height}x{gc.width} N={n}")
    el = time.perf_counter() - t0
    lines.append(f"Parity run: {sum(tot.values())} episodes, seed {seed}, {el:.0f} s "
                 "(sides 4-20, non-square, densities 0-0.35, N 3-100, obs_radius 1-5, T=32, "
                 "uniform or no-wait actions).")
    lines.append("")
    lines.append("| collision_system | on_target | episodes identical / total |")
    lines.append("|---|---|---|")
    for c in combos:
        lines.append(f"| {c[0]} | {c[1]} | {ok[c]} / {tot[c]} |")
    if fails:
        lines.append("")
        lines.append("Failures: " + "; ".join(fails[:20]))
    print("\n".join(lines[-12:]), flush=True)
    return not fails


@partial(jax.jit, static_argnums=0)
def _vscan(config, tasks, actions):
    return jax.vmap(partial(E.scan_actions, config))(tasks, actions)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="64,20", help="square map sides, comma separated")
    p.add_argument("--agents", type=int, default=64)
    p.add_argument("--collision", default="soft", choices=E.COLLISION_SYSTEMS)
    p.add_argument("--on-target", default="nothing", choices=E.ON_TARGET_MODES)
    p.add_argument("--density", type=float, default=0.3)
    p.add_argument("--steps", type=int, default=64, help="steps per timed episode")
    p.add_argument("--batches", default="1,64,1024", help="JAX batch sizes (episodes)")
    p.add_argument("--bfs-batches", default="8", help="BFS batch sizes (tasks of N fields each)")
    p.add_argument("--tasks", type=int, default=8, help="distinct pogema tasks (tiled to the batch)")
    p.add_argument("--pogema-seconds", type=float, default=20.0, help="time budget for pogema stepping")
    p.add_argument("--parity", type=int, default=0, help="also run a parity check on this many episodes")
    p.add_argument("--no-bench", action="store_true")
    p.add_argument("--out", default=str(ROOT / "experiments" / "results" / "env.md"))
    p.add_argument("--append", action="store_true", help="append to --out instead of overwriting")
    args = p.parse_args(argv)

    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [f"## steam_jax env benchmark ({now})", "",
             f"Command: `python experiments/bench_env.py {' '.join(sys.argv[1:] if argv is None else argv)}`",
             f"Machine: {platform.machine()}, {os.cpu_count()} CPU cores (shared), no GPU; jax {jax.__version__} "
             f"({jax.default_backend()}), pogema 1.4.0.", ""]
    ok = True
    if not args.no_bench:
        bench(args, lines)
        lines.append("")
    if args.parity:
        ok = parity(args.parity, lines)
        lines.append("")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "a" if args.append else "w") as f:
        f.write("\n".join(lines) + "\n")
    print(f"wrote {out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
