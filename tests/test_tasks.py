"""Tests for steam_jax.tasks: validation, sampling invariants, goal sequences, batching."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import maps, tasks
from steam_jax.maps import MapSpec, parse_map

OPEN = parse_map("....\n.##.\n....")  # one component, 10 free cells
TWO_COMPONENTS = parse_map("..#..\n..###\n###..")  # three components: 4, 2 and 2 cells


def _invariants(task, spec: MapSpec, n: int):
    starts = np.asarray(task.starts)
    goals = np.asarray(task.goals)[:, 0]
    assert starts.shape == (n, 2) and goals.shape == (n, 2)
    assert task.starts.dtype == jnp.int32 and task.goals.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(task.obstacles), spec.obstacles)
    np.testing.assert_array_equal(np.asarray(task.map_shape), spec.shape)
    assert len({tuple(p) for p in starts.tolist()}) == n, "starts not distinct"
    assert len({tuple(p) for p in goals.tolist()}) == n, "goals not distinct"
    assert not ({tuple(p) for p in starts.tolist()} & {tuple(p) for p in goals.tolist()}), "start/goal overlap"
    assert spec.start_ok[starts[:, 0], starts[:, 1]].all(), "start on an ineligible cell"
    assert spec.goal_ok[goals[:, 0], goals[:, 1]].all(), "goal on an ineligible cell"
    lab = tasks.components(spec.obstacles)
    np.testing.assert_array_equal(lab[starts[:, 0], starts[:, 1]], lab[goals[:, 0], goals[:, 1]])


# --------------------------------------------------------------------------------------------- make_task


def test_components_hand_values():
    lab = tasks.components(TWO_COMPONENTS.obstacles)
    sizes = sorted(np.bincount(lab.ravel())[1:].tolist())
    assert sizes == [2, 2, 4]
    assert lab[0, 0] == lab[1, 1] != lab[0, 3] == lab[0, 4]
    assert lab[2, 3] == lab[2, 4] != lab[0, 3]
    assert (lab == 0).sum() == 7


def test_make_task_valid_and_shapes():
    t = tasks.make_task(OPEN.obstacles, [[0, 0], [2, 3]], [[2, 0], [0, 3]])
    assert t.goals.shape == (2, 1, 2) and t.starts.dtype == jnp.int32 and t.obstacles.dtype == jnp.bool_
    np.testing.assert_array_equal(t.map_shape, [3, 4])
    np.testing.assert_array_equal(t.goals[:, 0], [[2, 0], [0, 3]])
    seq = tasks.make_task(OPEN, np.array([[0, 0]]), np.array([[[2, 0], [0, 3], [0, 0]]]))
    assert seq.goals.shape == (1, 3, 2)
    # start on its own goal is allowed (a trivially finished agent), as in POGEMA.
    tasks.make_task(OPEN.obstacles, [[0, 0]], [[0, 0]])
    # 0/1 obstacles are accepted.
    tasks.make_task(OPEN.obstacles.astype(int), [[0, 0]], [[0, 1]])


@pytest.mark.parametrize(
    "starts, goals, match",
    [
        ([[1, 1]], [[0, 0]], r"start of agent 0 = \[1, 1\] is on an obstacle"),
        ([[0, 0], [3, 0]], [[0, 1], [0, 2]], r"start of agent 1 = \[3, 0\] is outside the 3x4 map"),
        ([[0, 0], [0, -1]], [[0, 1], [0, 2]], r"start of agent 1 .* outside"),
        ([[0, 0]], [[1, 2]], r"goal of agent 0 = \[1, 2\] is on an obstacle"),
        ([[0, 0]], [[0, 4]], r"goal of agent 0 = \[0, 4\] is outside"),
        ([[0, 0], [0, 0]], [[0, 1], [0, 2]], r"duplicate starts: agents 0 and 1"),
        ([[0, 0], [0, 1]], [[2, 2], [2, 2]], r"duplicate goals: agents 0 and 1"),
        ([[0, 0], [0, 1]], [[2, 2]], r"starts has 2 agents but goals has 1"),
        ([[0, 0, 0]], [[2, 2]], r"starts must be \(N, 2\)"),
        (np.zeros((0, 2), int), np.zeros((0, 2), int), r"N >= 1"),
        ([[0, 0]], [2, 2], r"goals must be"),
        ([[0.5, 0]], [[2, 2]], r"integer"),
    ],
)
def test_make_task_errors(starts, goals, match):
    with pytest.raises(ValueError, match=match):
        tasks.make_task(OPEN.obstacles, starts, goals)


def test_make_task_goal_sequence_errors_name_the_goal():
    with pytest.raises(ValueError, match=r"goal of agent 0 \(goal 1\) = \[1, 1\] is on an obstacle"):
        tasks.make_task(OPEN.obstacles, [[0, 0]], [[[0, 1], [1, 1]]])
    with pytest.raises(ValueError, match=r"goal \[2, 3\] of agent 0 \(goal 1\) is unreachable"):
        tasks.make_task(TWO_COMPONENTS.obstacles, [[0, 0]], [[[1, 1], [2, 3]]])


def test_make_task_reachability():
    with pytest.raises(ValueError, match=r"goal \[0, 3\] of agent 1 is unreachable from its start \[1, 0\]"):
        tasks.make_task(TWO_COMPONENTS.obstacles, [[0, 0], [1, 0]], [[1, 1], [0, 3]])
    t = tasks.make_task(TWO_COMPONENTS.obstacles, [[0, 0], [1, 0]], [[1, 1], [0, 3]], check_reachable=False)
    np.testing.assert_array_equal(t.goals[1, 0], [0, 3])


def test_make_task_bad_obstacles():
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        tasks.make_task(np.zeros(4, bool), [[0, 0]], [[0, 1]])
    with pytest.raises(ValueError, match="0/1"):
        tasks.make_task(np.full((2, 2), 2), [[0, 0]], [[0, 1]])


# --------------------------------------------------------------------------------------------- sample_task


@pytest.fixture(scope="module")
def bench_specs():
    rnd = maps.benchmark_maps("random")
    mz = maps.benchmark_maps("mazes")
    return {
        "random": parse_map(rnd["validation-random-seed-005"]),
        "maze": parse_map(mz["validation-mazes-seed-003"]),
        "warehouse": parse_map(maps.warehouse_map()),
    }


@pytest.mark.parametrize("which, n", [("random", 64), ("maze", 48), ("warehouse", 192), ("warehouse", 7)])
def test_sample_task_invariants_over_many_keys(bench_specs, which, n):
    spec = bench_specs[which]
    for i in range(25):
        _invariants(tasks.sample_task(jax.random.key(i), spec, n), spec, n)


def test_sample_task_tight_capacity_multi_component():
    spec = TWO_COMPONENTS  # capacities 2 + 1 + 1
    assert tasks.task_capacity(spec) == 4
    for i in range(60):
        _invariants(tasks.sample_task(jax.random.key(i), spec, 4), spec, 4)
    with pytest.raises(ValueError, match="num_agents=5 exceeds this map's capacity of 4"):
        tasks.sample_task(jax.random.key(0), spec, 5)


def test_sample_task_tight_eligibility():
    # One component: '@' start-only, two '.' (both), one '$' goal-only -> capacity 2. Two agents fit
    # only if a '.' cell is not wasted as a second start: start {@, .}, goals {., $}.
    spec = parse_map("@..$")
    assert tasks.task_capacity(spec) == 2
    seen = set()
    for i in range(60):
        t = tasks.sample_task(jax.random.key(i), spec, 2)
        _invariants(t, spec, 2)
        seen.add(tuple(map(tuple, np.asarray(t.starts).tolist())))
    assert len(seen) > 1
    # '!' is neither: '@!!$' has capacity 1; '@@' has no goal cell at all.
    assert tasks.task_capacity(parse_map("@!!$")) == 1
    with pytest.raises(ValueError, match="capacity of 0"):
        tasks.sample_task(jax.random.key(0), parse_map("@@\n##"), 1)


def test_sample_task_isolated_cells_get_no_agent():
    spec = parse_map(".#.#...")  # two singletons and a 3-cell corridor -> capacity 1
    assert tasks.task_capacity(spec) == 1
    for i in range(20):
        t = tasks.sample_task(jax.random.key(i), spec, 1)
        assert int(t.starts[0, 1]) >= 4 and int(t.goals[0, 0, 1]) >= 4


def test_sample_task_deterministic_in_key_and_input_forms():
    a = tasks.sample_task(jax.random.key(7), OPEN, 4)
    b = tasks.sample_task(jax.random.key(7), OPEN.obstacles, 4)
    c = tasks.sample_task(jax.random.PRNGKey(7), maps.write_map(OPEN), 4)
    d = tasks.sample_task(jax.random.key(8), OPEN, 4)
    for x in (b, c):
        np.testing.assert_array_equal(a.starts, x.starts)
        np.testing.assert_array_equal(a.goals, x.goals)
    assert not (np.array_equal(a.starts, d.starts) and np.array_equal(a.goals, d.goals))


def test_sample_task_roughly_uniform_on_open_map():
    # 3x3 open map, 1 agent: start uniform over 9 cells, goal uniform over the other 8.
    spec = parse_map("...\n...\n...")
    counts_s = np.zeros(9, int)
    counts_g = np.zeros(9, int)
    for i in range(450):
        t = tasks.sample_task(jax.random.key(i), spec, 1)
        counts_s[int(t.starts[0, 0]) * 3 + int(t.starts[0, 1])] += 1
        counts_g[int(t.goals[0, 0, 0]) * 3 + int(t.goals[0, 0, 1])] += 1
    # Expected 50 each; 4.5 sigma band of a binomial(450, 1/9) is about +-30.
    assert counts_s.min() > 20 and counts_s.max() < 80
    assert counts_g.min() > 20 and counts_g.max() < 80


def test_sample_task_errors():
    with pytest.raises(ValueError, match="num_agents must be a positive integer"):
        tasks.sample_task(jax.random.key(0), OPEN, 0)
    with pytest.raises(ValueError, match="num_agents must be a positive integer"):
        tasks.sample_task(jax.random.key(0), OPEN, 1.5)
    with pytest.raises(ValueError, match="capacity of 5"):
        tasks.sample_task(jax.random.key(0), OPEN, 6)
    with pytest.raises(ValueError, match="make_task"):
        tasks.sample_task(jax.random.key(0), parse_map("a.A"), 1)
    with pytest.raises(ValueError, match="num_goals"):
        tasks.sample_task(jax.random.key(0), OPEN, 1, num_goals=0)


def test_sample_task_with_goal_sequence_is_valid(bench_specs):
    spec = bench_specs["warehouse"]
    t = tasks.sample_task(jax.random.key(3), spec, 32, num_goals=6)
    assert t.goals.shape == (32, 6, 2)
    g = np.asarray(t.goals)
    assert spec.goal_ok[g[..., 0], g[..., 1]].all()  # later goals honour goal_ok too
    assert (np.abs(np.diff(g, axis=1)).sum(-1) > 0).all()
    tasks.make_task(t.obstacles, t.starts, t.goals)  # validates reachability of every goal


# --------------------------------------------------------------------------------------------- goal sequences


def test_sample_goal_sequence_invariants():
    spec = TWO_COMPONENTS
    goals = np.array([[0, 0], [0, 3], [2, 4]])
    lab = tasks.components(spec.obstacles)
    for i in range(20):
        seq = np.asarray(tasks.sample_goal_sequence(jax.random.key(i), spec.obstacles, goals, 12))
        assert seq.shape == (3, 12, 2) and seq.dtype == np.int32
        np.testing.assert_array_equal(seq[:, 0], goals)
        assert (np.abs(np.diff(seq, axis=1)).sum(-1) > 0).all(), "a goal repeated the one just reached"
        assert not spec.obstacles[seq[..., 0], seq[..., 1]].any()
        np.testing.assert_array_equal(lab[seq[..., 0], seq[..., 1]], lab[goals[:, 0], goals[:, 1]][:, None].repeat(12, 1))
    # Agents 1 and 2 have 2-cell components: their sequences must alternate.
    seq = np.asarray(tasks.sample_goal_sequence(jax.random.key(0), spec.obstacles, goals, 6))
    np.testing.assert_array_equal(seq[1], [[0, 3], [0, 4]] * 3)
    np.testing.assert_array_equal(seq[2], [[2, 4], [2, 3]] * 3)


def test_sample_goal_sequence_covers_component_uniformly():
    obs = np.zeros((1, 5), bool)
    seq = np.asarray(tasks.sample_goal_sequence(jax.random.key(1), obs, np.array([[0, 2]]), 2001))
    cols = seq[0, :, 1]
    trans = np.zeros((5, 5), int)
    np.add.at(trans, (cols[:-1], cols[1:]), 1)
    assert (np.diag(trans) == 0).all()
    off = trans[~np.eye(5, dtype=bool)]
    assert off.min() > 60 and off.max() < 150  # 2000 transitions over 20 pairs: ~100 each


def test_sample_goal_sequence_goal_ok_and_errors():
    obs = np.zeros((1, 4), bool)
    ok = np.array([[True, False, True, True]])
    seq = np.asarray(tasks.sample_goal_sequence(jax.random.key(0), obs, np.array([[0, 1]]), 30, goal_ok=ok))
    assert (seq[0, 1:, 1] != 1).all()
    np.testing.assert_array_equal(seq[0, 0], [0, 1])
    with pytest.raises(ValueError, match="1 eligible goal cell"):
        tasks.sample_goal_sequence(jax.random.key(0), np.array([[False, True, False]]), np.array([[0, 0]]), 2)
    with pytest.raises(ValueError, match="on an obstacle"):
        tasks.sample_goal_sequence(jax.random.key(0), np.array([[False, True]]), np.array([[0, 1]]), 2)
    with pytest.raises(ValueError, match="length"):
        tasks.sample_goal_sequence(jax.random.key(0), obs, np.array([[0, 1]]), 0)
    one = tasks.sample_goal_sequence(jax.random.key(0), np.array([[False]]), np.array([[0, 0]]), 1)
    np.testing.assert_array_equal(one, [[[0, 0]]])


# --------------------------------------------------------------------------------------------- batching


def test_batch_tasks_pads_and_preserves():
    t1 = tasks.make_task(OPEN.obstacles, [[0, 0], [2, 3]], [[2, 0], [0, 3]])
    small = parse_map("..\n..")
    t2 = tasks.make_task(small.obstacles, [[0, 0], [1, 1]], [[1, 0], [0, 1]])
    b = tasks.batch_tasks([t1, t2])
    assert b.obstacles.shape == (2, 3, 4) and b.starts.shape == (2, 2, 2) and b.goals.shape == (2, 2, 1, 2)
    np.testing.assert_array_equal(b.map_shape, [[3, 4], [2, 2]])
    np.testing.assert_array_equal(b.obstacles[1], [[0, 0, 1, 1], [0, 0, 1, 1], [1, 1, 1, 1]])
    np.testing.assert_array_equal(b.obstacles[0], OPEN.obstacles)
    np.testing.assert_array_equal(b.starts[1], t2.starts)
    np.testing.assert_array_equal(b.goals[0], t1.goals)


def test_batch_padding_changes_no_distance():
    from steam_jax.cost2go import distance_fields

    small = parse_map(".#.\n...")
    t = tasks.make_task(small.obstacles, [[0, 0]], [[0, 2]])
    big = tasks.make_task(OPEN.obstacles, [[0, 0]], [[2, 3]])
    b = tasks.batch_tasks([t, big])
    padded = np.asarray(jax.vmap(distance_fields)(b.obstacles, b.goals[:, :, 0]))
    np.testing.assert_array_equal(padded[0, :, :2, :3], np.asarray(distance_fields(t.obstacles, t.goals[:, 0])))
    np.testing.assert_array_equal(padded[0, 0], [[4, np.inf, 0, np.inf], [3, 2, 1, np.inf], [np.inf] * 4])


def test_batch_tasks_errors():
    t1 = tasks.make_task(OPEN.obstacles, [[0, 0]], [[0, 1]])
    t2 = tasks.make_task(OPEN.obstacles, [[0, 0], [2, 3]], [[0, 1], [2, 2]])
    t3 = tasks.make_task(OPEN.obstacles, [[0, 0]], [[[0, 1], [0, 2]]])
    with pytest.raises(ValueError, match="same number of agents: task 0 has 1, task 1 has 2"):
        tasks.batch_tasks([t1, t2])
    with pytest.raises(ValueError, match="goal-sequence length G"):
        tasks.batch_tasks([t1, t3])
    with pytest.raises(ValueError, match="at least one"):
        tasks.batch_tasks([])
    with pytest.raises(ValueError, match="single-episode"):
        tasks.batch_tasks([tasks.batch_tasks([t1, t1])])
