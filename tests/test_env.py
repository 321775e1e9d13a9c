"""steam_jax.env: hand-computed collision cases, on-target modes, invariants, padding, jit/vmap."""

from __future__ import annotations

from functools import partial

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import env as E
from steam_jax.types import MOVES_NP, Task

W, U, D, L, R = 0, 1, 2, 3, 4
SYSTEMS = E.COLLISION_SYSTEMS


def make_task(starts, goals=None, shape=(5, 5), obstacles=()):
    obst = np.zeros(shape, bool)
    for r, c in obstacles:
        obst[r, c] = True
    starts = np.asarray(starts, np.int32)
    if goals is None:  # far-away goals that nobody reaches in one step
        goals = [(shape[0] - 1, shape[1] - 1 - i) for i in range(len(starts))]
    goals = np.asarray(goals, np.int32)
    if goals.ndim == 2:
        goals = goals[:, None, :]
    return Task(obstacles=obst, starts=starts, goals=goals, map_shape=np.asarray(shape, np.int32))


@partial(jax.jit, static_argnums=0)
def _reset_step(cfg, task, actions):
    return E.step(cfg, E.reset(cfg, task), actions)


def one_step(cs, task, actions, on_target="nothing", T=16):
    cfg = E.EnvConfig(collision_system=cs, on_target=on_target, max_episode_steps=T)
    st, info = _reset_step(cfg, task, jnp.asarray(actions, jnp.int32))
    return np.asarray(st.positions).tolist(), info


# ---------------------------------------------------------------- collision rules, hand computed

@pytest.mark.parametrize("cs", SYSTEMS)
def test_swap_blocked_in_all_systems(cs):
    pos, info = one_step(cs, make_task([(2, 1), (2, 2)]), [R, L])
    assert pos == [[2, 1], [2, 2]]
    assert list(np.asarray(info.blocked)) == [True, True]


@pytest.mark.parametrize("cs,expect", [("soft", [[2, 2], [2, 3]]), ("priority", [[2, 2], [2, 3]]),
                                       ("block_both", [[2, 1], [2, 3]])])
def test_vertex_conflict(cs, expect):
    pos, _ = one_step(cs, make_task([(2, 1), (2, 3)]), [R, L])
    assert pos == expect  # lowest index wins (soft/priority); both stay (block_both)
    pos, _ = one_step(cs, make_task([(2, 3), (2, 1)]), [L, R])  # same conflict, indices swapped
    assert pos == ([[2, 3], [2, 1]] if cs == "block_both" else [[2, 2], [2, 1]])


@pytest.mark.parametrize("cs,expect", [("soft", [[2, 2], [2, 3]]), ("priority", [[2, 1], [2, 3]]),
                                       ("block_both", [[2, 1], [2, 3]])])
def test_follow_higher_index_leader(cs, expect):
    # agent 0 follows agent 1 into the cell agent 1 leaves
    pos, _ = one_step(cs, make_task([(2, 1), (2, 2)]), [R, R])
    assert pos == expect


@pytest.mark.parametrize("cs,expect", [("soft", [[2, 3], [2, 2]]), ("priority", [[2, 3], [2, 2]]),
                                       ("block_both", [[2, 3], [2, 1]])])
def test_follow_lower_index_leader(cs, expect):
    pos, _ = one_step(cs, make_task([(2, 2), (2, 1)]), [R, R])
    assert pos == expect


@pytest.mark.parametrize("cs,rotates", [("soft", True), ("priority", False), ("block_both", False)])
def test_four_cycle(cs, rotates):
    starts = [(0, 0), (0, 1), (1, 1), (1, 0)]
    pos, _ = one_step(cs, make_task(starts), [R, D, L, U])
    assert pos == ([[0, 1], [1, 1], [1, 0], [0, 0]] if rotates else [list(s) for s in starts])


def test_soft_chain_blocked_by_stayer_and_released():
    task = make_task([(2, 0), (2, 1), (2, 2)])
    pos, info = one_step("soft", task, [R, R, W])
    assert pos == [[2, 0], [2, 1], [2, 2]]
    assert list(np.asarray(info.blocked)) == [True, True, False]
    pos, _ = one_step("soft", task, [R, R, U])
    assert pos == [[2, 1], [2, 2], [1, 2]]
    # a loser of a vertex conflict blocks whoever follows it
    pos, _ = one_step("soft", make_task([(1, 2), (2, 1), (2, 0)]), [D, R, R])  # 0 wins (2, 2)
    assert pos == [[2, 2], [2, 1], [2, 0]]
    pos, _ = one_step("soft", make_task([(2, 0), (1, 2), (2, 1)]), [R, D, R])  # 1 wins, 2 stays, 0 too
    assert pos == [[2, 0], [2, 2], [2, 1]]


@pytest.mark.parametrize("cs", SYSTEMS)
def test_obstacles_and_borders(cs):
    task = make_task([(0, 0), (2, 2)], obstacles=[(2, 3)])
    pos, info = one_step(cs, task, [U, R])
    assert pos == [[0, 0], [2, 2]]
    assert not np.asarray(info.blocked).any()  # aiming at an obstacle/off-map is not "blocked"
    pos, _ = one_step(cs, task, [L, D])
    assert pos == [[0, 0], [3, 2]]


def test_invalid_actions_are_wait_and_flagged():
    pos, info = one_step("soft", make_task([(2, 1), (2, 3)]), [7, -1])
    assert pos == [[2, 1], [2, 3]]
    assert list(np.asarray(info.invalid_action)) == [True, True]


def test_check_actions():
    assert E.check_actions([0, 4, 2], 3).dtype == np.int32
    assert E.check_actions(np.zeros((7, 3), np.int64), 3).shape == (7, 3)
    with pytest.raises(ValueError, match="0..4"):
        E.check_actions([0, 5, 2], 3)
    with pytest.raises(ValueError, match="0..4"):
        E.check_actions([0, -1, 2], 3)
    with pytest.raises(ValueError, match="shape"):
        E.check_actions([0, 1], 3)
    with pytest.raises(ValueError, match="integers"):
        E.check_actions([0.0, 1.0, 2.0], 3)


@pytest.mark.parametrize("kw,field", [(dict(collision_system="overlap"), "collision_system"),
                                      (dict(on_target="stay"), "on_target"),
                                      (dict(max_episode_steps=0), "max_episode_steps"),
                                      (dict(obs_radius=0), "obs_radius")])
def test_env_config_validation(kw, field):
    with pytest.raises(ValueError, match=field):
        E.EnvConfig(**kw)
    assert hash(E.EnvConfig()) == hash(E.EnvConfig())


def test_check_task():
    cfg = E.EnvConfig()
    E.check_task(cfg, make_task([(0, 0), (1, 1)]))
    with pytest.raises(ValueError, match="obstacles"):
        E.check_task(cfg, make_task([(0, 0), (1, 1)], obstacles=[(1, 1)]))
    with pytest.raises(ValueError, match="distinct"):
        E.check_task(cfg, make_task([(0, 0), (0, 0)]))
    with pytest.raises(ValueError, match="outside"):
        E.check_task(cfg, make_task([(0, 0), (9, 1)]))
    with pytest.raises(ValueError, match="G >= 2"):
        E.check_task(E.EnvConfig(on_target="restart"), make_task([(0, 0), (1, 1)]))


# ---------------------------------------------------------------- on-target modes

def run(cfg, task, actions):
    return jax.jit(E.scan_actions, static_argnums=0)(cfg, task, np.asarray(actions, np.int32))


@pytest.mark.parametrize("cs", SYSTEMS)
def test_finish_hides_agent_and_frees_cell(cs):
    # agent 0 reaches (2, 2) at step 0 and disappears; agent 1 enters (2, 2) at step 1
    task = make_task([(2, 1), (2, 3)], goals=[(2, 2), (0, 0)])
    cfg = E.EnvConfig(collision_system=cs, on_target="finish", max_episode_steps=8)
    _, tr = run(cfg, task, [[R, W], [R, L], [W, W]])
    assert np.asarray(tr["positions"][0]).tolist() == [[2, 2], [2, 3]]
    assert np.asarray(tr["active"][0]).tolist() == [False, True]
    assert np.asarray(tr["terminated"][0]).tolist() == [True, False]
    assert np.asarray(tr["on_goal"][0]).tolist() == [True, False]
    # hidden agent still reported at its goal, ignores its actions, and no longer occupies the cell
    assert np.asarray(tr["positions"][1]).tolist() == [[2, 2], [2, 2]]
    assert np.asarray(tr["terminated"][1]).tolist() == [True, False]
    assert not np.asarray(tr["on_goal"][1]).any()


def test_finish_done_when_all_arrived():
    task = make_task([(2, 1), (2, 3)], goals=[(2, 2), (2, 4)])
    cfg = E.EnvConfig(on_target="finish", max_episode_steps=8)
    final, tr = run(cfg, task, [[R, W], [W, R], [W, W]])
    assert np.asarray(tr["done"]).tolist() == [False, True, True]
    assert int(final.step) == 2 and bool(final.done)
    assert np.asarray(final.arrived_step).tolist() == [0, 1]


def test_nothing_terminates_only_when_all_on_goal_at_once():
    task = make_task([(2, 1), (2, 3)], goals=[(2, 2), (2, 4)])
    cfg = E.EnvConfig(on_target="nothing", max_episode_steps=8)
    _, tr = run(cfg, task, [[R, W], [L, R], [R, W], [W, W]])
    # step 0: agent 0 on goal; step 1: 0 leaves, 1 arrives; step 2: both on goal
    assert np.asarray(tr["terminated"]).tolist() == [[False, False], [False, False], [True, True],
                                                      [False, False]]
    assert np.asarray(tr["done"]).tolist() == [False, False, True, True]
    assert np.asarray(tr["active"]).all()


def test_restart_consumes_goal_queue():
    goals = np.array([[(2, 2), (2, 1), (0, 0)], [(4, 4), (4, 3), (4, 2)]], np.int32)  # (N, G, 2)
    task = make_task([(2, 1), (2, 3)], goals=goals)
    cfg = E.EnvConfig(on_target="restart", max_episode_steps=4)
    final, tr = run(cfg, task, [[R, W], [L, W], [U, W], [W, W]])
    assert np.asarray(tr["goals"][0]).tolist() == [[2, 1], [4, 4]]
    assert np.asarray(tr["goals"][1]).tolist() == [[0, 0], [4, 4]]
    assert np.asarray(tr["on_goal"][:, 0]).tolist() == [True, True, False, False]
    assert not np.asarray(tr["terminated"]).any()
    assert np.asarray(tr["done"]).tolist() == [False, False, False, True]
    assert np.asarray(final.num_arrivals).tolist() == [2, 0]
    assert np.asarray(final.goal_index).tolist() == [2, 0]


def test_truncation_and_noop_after_done():
    task = make_task([(2, 1), (2, 3)])
    cfg = E.EnvConfig(max_episode_steps=3)
    state = E.reset(cfg, task)
    stepf = jax.jit(E.step, static_argnums=0)
    for t in range(3):
        state, info = stepf(cfg, state, jnp.array([U, D]))
        assert bool(info.truncated) == (t == 2) and bool(info.done) == (t == 2)
    after, info = stepf(cfg, state, jnp.array([D, U]))
    chex.assert_trees_all_equal(after, state)
    assert not np.asarray(info.moved).any() and bool(info.done) and not bool(info.truncated)


# ---------------------------------------------------------------- invariants on random episodes

def random_task(rng, h, w, n, density, g=1):
    while True:
        obst = rng.random((h, w)) < density
        free = np.argwhere(~obst)
        if len(free) >= 2 * n:
            break
    pick = rng.permutation(len(free))
    starts = free[pick[:n]]
    goals = np.stack([free[rng.permutation(len(free))[:g]] for _ in range(n)])  # (n, g, 2)
    goals[:, 0] = free[pick[n:2 * n]]
    return Task(obstacles=obst, starts=starts.astype(np.int32), goals=goals.astype(np.int32),
                map_shape=np.asarray((h, w), np.int32))


def _batch(rng, count, h, w, n, g, t, lo_action=0):
    tasks = [random_task(rng, h, w, n, rng.uniform(0.0, 0.3), g) for _ in range(count)]
    tasks = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *tasks)
    actions = rng.integers(lo_action, 5, size=(count, t, n)).astype(np.int32)
    return tasks, actions


@partial(jax.jit, static_argnums=0)
def _vrun(cfg, tasks, actions):
    return jax.vmap(partial(E.scan_actions, cfg))(tasks, actions)


@pytest.fixture(scope="module")
def random_batch():
    rng = np.random.default_rng(0)
    return _batch(rng, 24, 9, 10, 30, 25, 24, lo_action=1)


@pytest.mark.parametrize("cs", SYSTEMS)
@pytest.mark.parametrize("ot", E.ON_TARGET_MODES)
def test_invariants(cs, ot, random_batch):
    tasks, actions = random_batch
    if ot != "restart":
        tasks = tasks.replace(goals=tasks.goals[:, :, :1])
    cfg = E.EnvConfig(collision_system=cs, on_target=ot, max_episode_steps=actions.shape[1])
    _, tr = _vrun(cfg, tasks, actions)
    pos = np.concatenate([np.asarray(tasks.starts)[:, None], np.asarray(tr["positions"])], axis=1)
    act = np.concatenate([np.ones_like(np.asarray(tr["active"][:, :1])), np.asarray(tr["active"])], axis=1)
    obst = np.asarray(tasks.obstacles)
    b, t1, n, _ = pos.shape
    for e in range(b):
        assert not obst[e][pos[e, ..., 0], pos[e, ..., 1]].any(), "agent on an obstacle"
        for t in range(t1):
            cells = pos[e, t][act[e, t]]
            assert len({tuple(c) for c in cells}) == len(cells), f"shared cell ep {e} t {t}"
        d = np.abs(np.diff(pos[e], axis=0)).sum(-1)
        assert (d <= 1).all(), "move longer than one cell"
        for t in range(t1 - 1):
            a, bb = pos[e, t], pos[e, t + 1]
            moving = act[e, t] & (d[t] == 1)
            # no swaps: i moves onto j's old cell while j moves onto i's old cell
            i_to_j = (bb[:, None, :] == a[None, :, :]).all(-1) & moving[:, None] & moving[None, :]
            assert not (i_to_j & i_to_j.T).any(), f"swap ep {e} t {t}"
            # following: i enters j's old cell while j leaves it
            follow = np.argwhere(i_to_j)
            if cs == "block_both":
                assert len(follow) == 0
            if cs == "priority":
                assert all(j < i for i, j in follow)
    if ot == "finish":  # inactive agents sit on their goals and never come back
        g = np.asarray(tasks.goals[:, :, 0])
        on = (np.asarray(tr["positions"]) == g[:, None]).all(-1)
        assert (on | np.asarray(tr["active"])).all()
        assert (np.diff(np.asarray(tr["active"]).astype(int), axis=1) <= 0).all()


@pytest.mark.parametrize("cs,ot", [("soft", "restart"), ("priority", "finish"), ("block_both", "nothing")])
def test_padding_gives_identical_trajectories(cs, ot, random_batch):
    tasks, actions = random_batch  # same shapes as test_invariants: the unpadded run hits the jit cache
    if ot != "restart":
        tasks = tasks.replace(goals=tasks.goals[:, :, :1])
    padded = tasks.replace(obstacles=np.pad(np.asarray(tasks.obstacles), ((0, 0), (0, 4), (0, 3)),
                                            constant_values=True))
    cfg = E.EnvConfig(collision_system=cs, on_target=ot, max_episode_steps=actions.shape[1])
    f1, t1 = _vrun(cfg, tasks, actions)
    f2, t2 = _vrun(cfg, padded, actions)
    assert np.asarray(t1["moved"]).any()
    chex.assert_trees_all_equal(t1, t2)
    chex.assert_trees_all_equal(f1.replace(obstacles=None), f2.replace(obstacles=None))


def test_vmap_equals_single_episodes(random_batch):
    tasks, actions = random_batch
    cfg = E.EnvConfig(collision_system="soft", on_target="nothing", max_episode_steps=actions.shape[1])
    tk = tasks.replace(goals=tasks.goals[:, :, :1])
    _, tb = _vrun(cfg, tk, actions)
    for e in (0, 5):
        single = jax.tree_util.tree_map(lambda x: x[e], tk)
        _, ts = jax.jit(E.scan_actions, static_argnums=0)(cfg, single, actions[e])
        chex.assert_trees_all_equal(jax.tree_util.tree_map(lambda x: x[e], tb), ts)


def test_no_retracing_across_steps_and_episodes():
    cfg = E.EnvConfig(collision_system="soft", max_episode_steps=6)
    rng = np.random.default_rng(1)

    @chex.assert_max_traces(n=1)
    def _step(state, actions):
        return E.step(cfg, state, actions)

    stepf = jax.jit(_step)
    for _ in range(3):  # three episodes, same shapes
        state = E.reset(cfg, random_task(rng, 7, 7, 5, 0.2))
        for _ in range(8):
            state, _ = stepf(state, jnp.asarray(rng.integers(0, 5, size=5), jnp.int32))
    chex.clear_trace_counter()


def test_soft_long_chain_resolves():
    # 12 agents in a row all moving right behind a waiting head: nobody moves (a 12-round fixed point)
    n = 12
    task = make_task([(0, i) for i in range(n)], goals=[(3, i) for i in range(n)], shape=(4, n))
    pos, _ = one_step("soft", task, [R] * (n - 1) + [W])
    assert pos == [[0, i] for i in range(n)]
    pos, _ = one_step("soft", task, [R] * (n - 1) + [D])
    assert pos == [[0, i + 1] for i in range(n - 1)] + [[1, n - 1]]


def test_moves_table_is_pogemas():
    assert MOVES_NP.tolist() == [[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]]


def test_priority_fixed_point_equals_sequential_scan(random_batch, monkeypatch):
    tasks, actions = random_batch
    tasks = jax.tree_util.tree_map(lambda x: x[:10], tasks.replace(goals=tasks.goals[:, :, :1]))
    actions = actions[:10]
    # finish mode: agents disappear, so inactive agents are exercised too
    cfg = E.EnvConfig(collision_system="priority", on_target="finish", max_episode_steps=actions.shape[1])
    run = lambda: jax.jit(jax.vmap(partial(E.scan_actions, cfg)))(tasks, actions)  # noqa: E731
    _, fixed_point = run()
    monkeypatch.setattr(E, "_move_priority",
                        lambda free_t, t, p, act, is_move, occupant, grid: E._move_priority_scan(free_t, t, p, act,
                                                                                               grid.shape[0]))
    _, sequential = run()
    assert np.asarray(sequential["blocked"]).any()  # conflicts happen
    chex.assert_trees_all_equal(fixed_point, sequential)
