"""Step-for-step parity of steam_jax.env with pogema 1.4.0 (the acceptance test).

For every collision system x on_target mode: 34 random maps (sides 5-16, non-square, densities
0-0.35, obs_radius 1-5) and 5 benchmark maps (2 random, 2 mazes, the warehouse with its '@'/'$'
cells), with 4, 20 or 48 agents (each system and each mode sees all three), the task made by
``pogema_bridge.task_from_grid_config`` and the same random actions give identical positions, goals,
active flags, terminated/truncated flags and episode end at every step, and identical final metrics
from pogema's own metric wrappers: 9 x 39 = 351 episodes. The JAX side runs each mode as one vmapped
batch (all maps padded with obstacles to 33 x 46, which must not change anything).
"""

from __future__ import annotations

import warnings
from functools import partial

import jax
import numpy as np
import pytest
from conftest import BENCHMARK_MAPS  # the one place ../shared is resolved

pogema = pytest.importorskip("pogema")
from pogema import GridConfig  # noqa: E402

from steam_jax import env as E  # noqa: E402
from steam_jax import metrics as M  # noqa: E402
from steam_jax import pogema_bridge as B  # noqa: E402
from steam_jax.types import Task  # noqa: E402

warnings.filterwarnings("ignore")

MAPS_DIR = BENCHMARK_MAPS
COMBOS = [(cs, ot) for cs in E.COLLISION_SYSTEMS for ot in E.ON_TARGET_MODES]

# One compiled batch per mode: random maps and benchmark maps are padded with obstacles to the
# warehouse's 33 x 46 (padding must not change anything) and share N. N cycles over few/many/crowded
# so that every collision system and every on_target mode sees each N.
PAD_SHAPE = (33, 46)
N_CHOICES = (4, 20, 48)
SIDES = {4: (5, 12), 20: (8, 14), 48: (12, 16)}  # random map sides for each N
NUM_RANDOM, NUM_BENCH, T_STEPS = 34, 5, 28


def num_agents_for(cs, ot):
    return N_CHOICES[(E.COLLISION_SYSTEMS.index(cs) + E.ON_TARGET_MODES.index(ot)) % 3]


def pad_task(task: Task, shape) -> Task:
    """Pad obstacles with obstacle rows/cols on the bottom/right to ``shape``."""
    h, w = task.obstacles.shape
    obst = np.pad(task.obstacles, ((0, shape[0] - h), (0, shape[1] - w)), constant_values=True)
    return task.replace(obstacles=obst)


def stack_tasks(tasks):
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *tasks)


@partial(jax.jit, static_argnums=0)
def _jax_batch(config, tasks, actions):
    final, traj = jax.vmap(partial(E.scan_actions, config))(tasks, actions)
    return traj, jax.vmap(partial(M.episode_metrics, config))(final)


def _bench_maps():
    import yaml

    if not MAPS_DIR.exists():
        return None
    maps = {}
    for f, names in (("01-random", ["validation-random-seed-000", "validation-random-seed-007"]),
                     ("02-mazes", ["validation-mazes-seed-000", "validation-mazes-seed-005"]),
                     ("03-warehouse", ["wfi_warehouse"])):
        d = yaml.safe_load(open(MAPS_DIR / f"{f}.maps.yaml"))
        maps.update({k: d[k] for k in names})
    return maps


def _episode_configs(cs, ot, rng, bench_maps):
    n = num_agents_for(cs, ot)
    lo, hi = SIDES[n]
    keys = sorted(bench_maps) if bench_maps else []
    out = []
    while len(out) < NUM_RANDOM + (NUM_BENCH if keys else 0):
        seed = int(rng.integers(1 << 30))
        common = dict(num_agents=n, seed=seed, collision_system=cs, on_target=ot, max_episode_steps=T_STEPS)
        if len(out) < NUM_RANDOM:
            h, w = int(rng.integers(lo, hi + 1)), int(rng.integers(lo, hi + 1))
            gc = GridConfig(height=h, width=w, density=float(rng.uniform(0.0, 0.35)),
                            obs_radius=int(rng.integers(1, 6)), **common)
        else:
            gc = GridConfig(map=bench_maps[keys[(len(out) - NUM_RANDOM) % len(keys)]], obs_radius=5, **common)
        try:
            task = B.task_from_grid_config(gc)
        except OverflowError:
            continue
        # half uniform actions, half without waits (more conflicts)
        lo_a = 0 if len(out) % 2 == 0 else 1
        actions = rng.integers(lo_a, 5, size=(T_STEPS, n)).astype(np.int32)
        out.append((gc, pad_task(task, PAD_SHAPE), actions))
    return out


def _compare(ref, traj, i, m_jax, label):
    s = ref["num_steps"]
    assert ref["done"], label
    for key in ("positions", "goals", "active"):
        got = np.asarray(traj[key][i, :s])
        np.testing.assert_array_equal(got, ref[key][1:], err_msg=f"{label}: {key}")
    np.testing.assert_array_equal(np.asarray(traj["terminated"][i, :s]), ref["terminated"], err_msg=label)
    done = np.asarray(traj["done"][i])
    assert done[s - 1] and not done[: s - 1].any(), f"{label}: episode end differs (pogema: {s} steps)"
    np.testing.assert_array_equal(np.asarray(traj["truncated"][i, :s]), ref["truncated"][:, 0], err_msg=label)
    got_m = {k: float(v[i]) for k, v in m_jax.items()}
    assert set(got_m) == set(ref["metrics"]), label
    for k, v in ref["metrics"].items():
        assert got_m[k] == pytest.approx(v, rel=1e-6, abs=1e-6), f"{label}: metric {k}: {got_m[k]} vs {v}"


@pytest.fixture(scope="module")
def bench_maps():
    return _bench_maps()


@pytest.mark.parametrize("cs,ot", COMBOS)
def test_parity_step_for_step(cs, ot, bench_maps):
    rng = np.random.default_rng(COMBOS.index((cs, ot)))
    eps = _episode_configs(cs, ot, rng, bench_maps)
    config = B.env_config_from_grid_config(eps[0][0])
    traj, m_jax = _jax_batch(config, stack_tasks([e[1] for e in eps]), np.stack([e[2] for e in eps]))
    traj = jax.tree_util.tree_map(np.asarray, traj)
    for i, (gc, _, acts) in enumerate(eps):
        ref = B.replay_in_pogema(gc, acts)
        kind = "random" if i < NUM_RANDOM else "benchmark"
        _compare(ref, traj, i, m_jax, f"{cs}/{ot} {kind} ep {i} N={gc.num_agents} seed={gc.seed}")
    assert len(eps) == NUM_RANDOM + (NUM_BENCH if bench_maps else 0)


def test_benchmark_maps_present():
    if not MAPS_DIR.exists():
        pytest.skip(f"benchmark maps not found at {MAPS_DIR} (expected ../shared/benchmark-maps)")
    assert (MAPS_DIR / "03-warehouse.maps.yaml").exists()


def test_task_from_grid_config_matches_pogema_grid():
    gc = GridConfig(size=9, density=0.3, num_agents=6, seed=11, obs_radius=3)
    task = B.task_from_grid_config(gc)
    env = B.make_pogema_env(gc)
    g = env.unwrapped.grid
    np.testing.assert_array_equal(task.obstacles, np.asarray(g.get_obstacles(ignore_borders=True)) != 0)
    np.testing.assert_array_equal(task.starts, np.asarray(g.get_agents_xy(ignore_borders=True)))
    np.testing.assert_array_equal(task.goals[:, 0], np.asarray(g.get_targets_xy(ignore_borders=True)))
    assert task.goals.shape == (6, 1, 2) and task.obstacles.dtype == bool
    assert tuple(task.map_shape) == (9, 9)
    # pogema's own task generator: obstacles = default_rng(seed).binomial(1, density, (H, W))
    np.testing.assert_array_equal(task.obstacles, np.random.default_rng(11).binomial(1, 0.3, (9, 9)) == 1)


def test_lifelong_goal_sequence_shape_and_validity():
    gc = GridConfig(size=8, density=0.2, num_agents=5, seed=3, on_target="restart", max_episode_steps=20)
    task = B.task_from_grid_config(gc)
    assert task.goals.shape == (5, 21, 2)
    g = task.goals
    assert not task.obstacles[g[..., 0], g[..., 1]].any()
    assert (np.abs(np.diff(g, axis=1)).sum(-1) > 0).all()  # a new goal is never the goal just reached


def _sampled_actions(seed, n, t):
    """pogema's ``env.sample_actions()`` stream (ActionsSampler(5, seed))."""
    rng = np.random.default_rng(seed)
    return np.stack([rng.integers(5, size=n) for _ in range(t)]).astype(np.int32)


@pytest.mark.parametrize("n,t,csr,isr", [(2, 64, 0.0, 0.5), (2, 512, 1.0, 1.0), (5, 64, 0.0, 0.2)])
def test_pogema_oracle_test_metrics(n, t, csr, isr):
    """pogema's tests/test_pogema_env.py::test_metrics (priority/finish, seed 5, size 5)."""
    gc = GridConfig(num_agents=n, seed=5, size=5, max_episode_steps=t)
    task = B.task_from_grid_config(gc)
    config = B.env_config_from_grid_config(gc)
    final, _ = jax.jit(E.scan_actions, static_argnums=0)(config, task, _sampled_actions(5, n, t))
    m = M.episode_metrics(config, final)
    assert float(m["CSR"]) == csr and float(m["ISR"]) == pytest.approx(isr)


def test_pogema_oracle_test_moving():
    """pogema's tests/test_pogema_env.py::test_moving: 15 scripted steps, reward [1, 0] at the end."""
    gc = GridConfig(num_agents=2, size=6, obs_radius=2, density=0.3, seed=42)
    task = B.task_from_grid_config(gc)
    config = B.env_config_from_grid_config(gc)
    a0 = [4, 1, 3, 2, 2, 3, 3, 1, 1, 1, 4, 1, 4, 2, 4]
    actions = np.stack([a0, [0] * 15], axis=1).astype(np.int32)
    _, traj = E.scan_actions(config, task, actions)
    assert list(np.asarray(traj["on_goal"][-1])) == [True, False]  # pogema's reward [1, 0]
    assert list(np.asarray(traj["terminated"][-1])) == [True, False]
    assert not np.asarray(traj["on_goal"][:-1, 0]).any()
