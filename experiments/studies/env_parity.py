"""Step-for-step parity of steam_jax.env with pogema 1.4.0 on many random episodes, all 9 modes.

    python experiments/studies/env_parity.py --episodes 3000           # the study's run (~5 min on 2 cores)
    python experiments/studies/env_parity.py --episodes 90 --out parity.md

Random ``GridConfig``s (sides 4-20, non-square, densities 0-0.35, 3-100 agents, obs_radius 1-5,
32 steps, uniform or no-wait random actions) in every (collision system, on-target mode) pair; each
episode is replayed in pogema and compared at every step: positions, goals, active and terminated
flags, the episode end and the final metrics. The test suite re-checks a smaller set
(tests/test_env_parity.py); this is the large run.
"""

from __future__ import annotations

import argparse
import datetime
import sys
import time
import warnings
from functools import partial
from pathlib import Path

import jax
import numpy as np

warnings.filterwarnings("ignore")

from steam_jax import env as E  # noqa: E402
from steam_jax import metrics as M  # noqa: E402
from steam_jax import pogema_bridge as B  # noqa: E402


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


@partial(jax.jit, static_argnums=0)
def _vscan(config, tasks, actions):
    return jax.vmap(partial(E.scan_actions, config))(tasks, actions)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=3000)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--out", default=None, help="also write the table (markdown) here")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be >= 1")
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [f"Env parity with pogema ({now}; jax {jax.__version__}, pogema 1.4.0; "
             f"`python experiments/studies/env_parity.py {' '.join(sys.argv[1:] if argv is None else argv)}`)", ""]
    ok = parity(args.episodes, lines, args.seed)
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
