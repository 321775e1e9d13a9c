"""Tests of the in-repo LaCAM expert (steam_jax.experts): validity, completeness, errors, seeds."""

from __future__ import annotations

import itertools
from collections import deque

import numpy as np
import pytest
from conftest import BENCHMARK_MAPS  # the one place ../shared is resolved

pytest.importorskip("numba", reason="steam_jax.experts needs numba (pip install numba)")

from steam_jax.experts import (  # noqa: E402
    InvalidPlanError,
    NoSolutionError,
    plan_costs,
    plan_to_actions,
    replay_in_env,
    solve,
    validate_solution,
)

SHARED = BENCHMARK_MAPS


def grid(rows: str) -> np.ndarray:
    return np.array([[ch == "#" for ch in line] for line in rows.strip().splitlines()], bool)


def brute_force(obstacles, starts, goals):
    """Joint-state BFS under the same rules: (solvable, number of reachable configurations)."""
    h, w = obstacles.shape

    def moves(c):
        r, k = c
        out = [c]
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            a, b = r + dr, k + dc
            if 0 <= a < h and 0 <= b < w and not obstacles[a, b]:
                out.append((a, b))
        return out

    start = tuple(map(tuple, np.asarray(starts).tolist()))
    goal = tuple(map(tuple, np.asarray(goals).tolist()))
    seen = {start}
    queue = deque([start])
    found = False
    while queue:
        c = queue.popleft()
        found |= c == goal
        for nxt in itertools.product(*[moves(x) for x in c]):
            if len(set(nxt)) < len(nxt) or nxt in seen:
                continue
            if any(nxt[i] == c[j] and nxt[j] == c[i] and i != j for i in range(len(c)) for j in range(len(c))):
                continue
            seen.add(nxt)
            queue.append(nxt)
    return found, len(seen)


def random_instance(rng, h, w, density, n):
    """A random grid whose free cells form one component, with n distinct starts and goals."""
    while True:
        obs = rng.random((h, w)) < density
        free = np.argwhere(~obs)
        # keep the largest component only
        comp = -np.ones((h, w), int)
        best = None
        for r, c in free:
            if comp[r, c] >= 0:
                continue
            label = len(free) if best is None else r * w + c
            q = [(r, c)]
            comp[r, c] = label
            cells = []
            while q:
                a, b = q.pop()
                cells.append((a, b))
                for da, db in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                    x, y = a + da, b + db
                    if 0 <= x < h and 0 <= y < w and not obs[x, y] and comp[x, y] < 0:
                        comp[x, y] = label
                        q.append((x, y))
            if best is None or len(cells) > len(best):
                best = cells
        if best is not None and len(best) >= 2 * n:
            keep = np.zeros((h, w), bool)
            for a, b in best:
                keep[a, b] = True
            cells = np.array(best)
            s = cells[rng.choice(len(cells), n, replace=False)]
            g = cells[rng.choice(len(cells), n, replace=False)]
            return ~keep, s.astype(np.int32), g.astype(np.int32)


# ------------------------------------------------------------------------------------------------
# known-solvable puzzles

POCKET = grid(
    """
#####
.....
##.##
"""
)


def test_swap_through_side_pocket():
    starts, goals = np.array([[1, 0], [1, 4]]), np.array([[1, 4], [1, 0]])
    sol = solve(POCKET, starts, goals, time_limit=5)
    validate_solution(POCKET, starts, goals, sol.paths)
    assert sol.solved and sol.paths.dtype == np.int32 and sol.paths.shape[1:] == (2, 2)
    assert sol.soc >= sol.lower_bound == 8
    assert sol.makespan == sol.paths.shape[0] - 1
    # somebody must have used the pocket
    assert (sol.paths == np.array([2, 2])).all(-1).any()


def test_corridor_with_siding_three_agents():
    obs = grid(
        """
###.###
.......
"""
    )
    starts = np.array([[1, 0], [1, 1], [1, 6]])
    goals = np.array([[1, 6], [1, 5], [1, 0]])
    sol = solve(obs, starts, goals, time_limit=5, seed=3)
    validate_solution(obs, starts, goals, sol.paths)
    assert bool(brute_force(obs, starts, goals)[0])


@pytest.mark.parametrize("refine", [False, True])
def test_random_small_instances_valid(refine):
    rng = np.random.default_rng(0)
    for k in range(12):
        obs, s, g = random_instance(rng, 8, 9, 0.2, 4 + k)
        sol = solve(obs, s, g, time_limit=5, seed=k, refine=refine, refine_iters=30)
        validate_solution(obs, s, g, sol.paths)
        assert sol.soc >= sol.lower_bound
        assert (sol.soc, sol.makespan) == plan_costs(sol.paths, g)


def test_refinement_never_worse_and_reaches_optimum_on_open_grid():
    rng = np.random.default_rng(1)
    worse = 0
    for k in range(6):
        obs, s, g = random_instance(rng, 10, 10, 0.15, 20)
        plain = solve(obs, s, g, seed=k)
        ref = solve(obs, s, g, seed=k, refine=True, refine_iters=200)
        validate_solution(obs, s, g, ref.paths)
        assert ref.soc <= plain.soc
        worse += ref.soc < plain.soc
    assert worse > 0  # the refiner does something
    # two agents with free space: LNS replans both optimally (each on a shortest path)
    obs = np.zeros((5, 5), bool)
    s, g = np.array([[0, 0], [4, 4]]), np.array([[4, 4], [0, 0]])
    ref = solve(obs, s, g, refine=True, refine_iters=50)
    assert ref.soc == ref.lower_bound == 16


@pytest.fixture(scope="module")
def puzzles():
    path = SHARED / "05-puzzles.maps.yaml"
    if not path.exists():
        pytest.skip(f"benchmark maps not found at {path}")
    pytest.importorskip("pogema")
    import yaml

    return yaml.safe_load(path.read_text())


def _pogema_task(map_str, n, seed):
    import pogema

    from steam_jax.pogema_bridge import task_from_grid_config

    gc = pogema.GridConfig(map=map_str, num_agents=n, seed=seed, obs_radius=5, on_target="nothing",
                           collision_system="soft", observation_type="MAPF", max_episode_steps=128)
    t = task_from_grid_config(gc)
    return np.asarray(t.obstacles, bool), np.asarray(t.starts), np.asarray(t.goals)[:, 0]


def test_puzzles_match_brute_force(puzzles):
    """5x5 puzzles, 2-3 agents: solved iff the joint-state BFS reaches the goal; exhaustion counts agree."""
    outcomes = []
    for name, m in puzzles.items():
        for n in (2, 3):
            obs, s, g = _pogema_task(m, n, seed=0)
            ok, reachable = brute_force(obs, s, g)
            try:
                sol = solve(obs, s, g, time_limit=10)
            except NoSolutionError as e:
                assert not ok, f"{name} n={n}: solvable but {e}"
                assert e.reason == "exhausted" and e.explored == reachable
                outcomes.append(False)
                continue
            assert ok
            validate_solution(obs, s, g, sol.paths)
            outcomes.append(True)
    assert sum(outcomes) >= 28  # most puzzles are solvable (puzzle-06 with 3 agents is not)


def test_puzzles_four_agents(puzzles):
    for name, m in puzzles.items():
        if name == "puzzle-06":  # a tree with two 1-cell leaves: exhausts 2002 configs (slow-ish)
            continue
        obs, s, g = _pogema_task(m, 4, seed=1)
        sol = solve(obs, s, g, time_limit=10, refine=True, refine_iters=20)
        validate_solution(obs, s, g, sol.paths)


# ------------------------------------------------------------------------------------------------
# unsolvable / timeouts


def test_unreachable_goal_raises_immediately():
    obs = grid(
        """
..#..
..#..
"""
    )
    with pytest.raises(NoSolutionError, match="unreachable") as ei:
        solve(obs, np.array([[0, 0]]), np.array([[0, 4]]), time_limit=5)
    assert ei.value.reason == "unreachable"


def test_dead_end_swap_is_exhausted():
    obs = grid(
        """
#####
...##
"""
    )
    s, g = np.array([[1, 0], [1, 2]]), np.array([[1, 2], [1, 0]])
    with pytest.raises(NoSolutionError, match="exhausted") as ei:
        solve(obs, s, g, time_limit=5)
    assert ei.value.reason == "exhausted"
    assert ei.value.explored == brute_force(obs, s, g)[1] == 3


def test_timeout_gives_clear_error():
    # an open 7x7 room with 12 agents, plus an impossible swap in a separate dead-end corridor:
    # the complete search cannot exhaust this space in 0.3 s
    obs = np.zeros((9, 9), bool)
    obs[7, :] = True
    obs[8, 3:] = True
    rng = np.random.default_rng(0)
    room = np.argwhere(~obs[:7])
    pick = room[rng.choice(len(room), 24, replace=False)]
    s = np.concatenate([pick[:12], [[8, 0], [8, 2]]])
    g = np.concatenate([pick[12:], [[8, 2], [8, 0]]])
    import time

    t0 = time.perf_counter()
    with pytest.raises(NoSolutionError, match=r"no solution within 0.3 s") as ei:
        solve(obs, s, g, time_limit=0.3)
    assert ei.value.reason == "timeout"
    assert time.perf_counter() - t0 < 3.0


# ------------------------------------------------------------------------------------------------
# determinism and input validation


def test_seeds_are_deterministic():
    rng = np.random.default_rng(5)
    obs, s, g = random_instance(rng, 10, 10, 0.25, 24)
    a = solve(obs, s, g, seed=7, refine=True, refine_iters=40)
    b = solve(obs, s, g, seed=7, refine=True, refine_iters=40)
    np.testing.assert_array_equal(a.paths, b.paths)
    assert (a.soc, a.nodes) == (b.soc, b.nodes)
    c = solve(obs, s, g, seed=7)
    d = solve(obs, s, g, seed=7)
    np.testing.assert_array_equal(c.paths, d.paths)


@pytest.mark.parametrize(
    "starts, goals, match",
    [
        ([[0, 0], [0, 0]], [[1, 1], [2, 2]], "share the cell"),
        ([[0, 0], [0, 1]], [[1, 1], [1, 1]], "share the cell"),
        ([[0, 0]], [[1, 1], [2, 2]], "agents"),
        ([[5, 0]], [[1, 1]], "outside"),
        ([[0, 0]], [[0, 2]], "obstacle"),
        ([[0, 0, 0]], [[1, 1]], "shape"),
        ([[0.5, 0]], [[1, 1]], "integer"),
    ],
)
def test_input_validation(starts, goals, match):
    obs = np.zeros((3, 3), bool)
    obs[0, 2] = True
    with pytest.raises(ValueError, match=match):
        solve(obs, np.array(starts), np.array(goals))


def test_bad_grid_and_time_limit():
    with pytest.raises(ValueError, match="obstacles"):
        solve(np.zeros(3, bool), np.array([[0, 0]]), np.array([[0, 1]]))
    with pytest.raises(ValueError, match="time_limit"):
        solve(np.zeros((2, 2), bool), np.array([[0, 0]]), np.array([[0, 1]]), time_limit=0)


def test_agents_already_on_goal():
    obs = np.zeros((3, 3), bool)
    s = np.array([[0, 0], [2, 2]])
    sol = solve(obs, s, s)
    assert sol.paths.shape == (1, 2, 2) and sol.soc == 0 and sol.makespan == 0


# ------------------------------------------------------------------------------------------------
# validator and action conversion


def test_validator_names_each_violation():
    obs = grid(
        """
....
.#..
"""
    )
    s = np.array([[0, 0], [0, 1]])
    g = np.array([[0, 1], [0, 0]])
    swap = np.array([s, g])
    with pytest.raises(InvalidPlanError, match="swap conflict of agents 0 and 1"):
        validate_solution(obs, s, g, swap)
    s2, g2 = np.array([[0, 0], [0, 2]]), np.array([[0, 1], [0, 2]])
    with pytest.raises(InvalidPlanError, match="step 1: vertex conflict of agents \\[0, 1\\] at \\(0, 1\\)"):
        validate_solution(obs, s2, g2, np.array([s2, [[0, 1], [0, 1]], g2]))
    with pytest.raises(InvalidPlanError, match="jumps"):
        validate_solution(obs, s[:1], np.array([[0, 2]]), np.array([[[0, 0]], [[0, 2]]]))
    with pytest.raises(InvalidPlanError, match="obstacle \\(1, 1\\)"):
        validate_solution(obs, np.array([[0, 1]]), np.array([[1, 2]]),
                          np.array([[[0, 1]], [[1, 1]], [[1, 2]]]))
    with pytest.raises(InvalidPlanError, match="not on its goal"):
        validate_solution(obs, s[:1], np.array([[0, 3]]), np.array([[[0, 0]], [[0, 1]]]))
    with pytest.raises(InvalidPlanError, match="starts at"):
        validate_solution(obs, s[:1], np.array([[0, 1]]), np.array([[[1, 0]], [[0, 0]], [[0, 1]]]))
    # following (0 moves into the cell 1 leaves) and a 4-cycle rotation are legal
    follow = np.array([[[0, 0], [0, 1]], [[0, 1], [0, 2]]])
    validate_solution(obs, follow[0], follow[-1], follow)
    sq = np.zeros((2, 2), bool)
    cyc = np.array([[[0, 0], [0, 1], [1, 1], [1, 0]], [[0, 1], [1, 1], [1, 0], [0, 0]]])
    validate_solution(sq, cyc[0], cyc[-1], cyc)


def test_plan_to_actions_hand_computed():
    paths = np.array([[[2, 2]], [[1, 2]], [[2, 2]], [[2, 1]], [[2, 2]], [[2, 2]]])
    np.testing.assert_array_equal(plan_to_actions(paths)[:, 0], [1, 2, 3, 4, 0])
    assert plan_costs(paths, np.array([[2, 2]])) == (4, 4)
    with pytest.raises(InvalidPlanError):
        plan_to_actions(np.array([[[0, 0]], [[1, 1]]]))


def test_replay_in_env_soft_collisions():
    pytest.importorskip("steam_jax.env")
    rng = np.random.default_rng(3)
    obs, s, g = random_instance(rng, 8, 8, 0.2, 14)
    sol = solve(obs, s, g, refine=True, refine_iters=30)
    out = replay_in_env(obs, s, g, sol.paths)
    assert out["steps"] == sol.makespan
    np.testing.assert_array_equal(out["positions"], g)
    # a rotation of four agents replays without blocking (soft collisions allow cycles)
    sq = np.zeros((8, 8), bool)
    cyc = np.array([[[0, 0], [0, 1], [1, 1], [1, 0]], [[0, 1], [1, 1], [1, 0], [0, 0]]])
    replay_in_env(sq, cyc[0], cyc[-1], cyc)
    # a plan with a swap is blocked by the env
    swap = np.array([[[0, 0], [0, 1]], [[0, 1], [0, 0]]])
    with pytest.raises(InvalidPlanError, match="blocked"):
        replay_in_env(sq, swap[0], swap[-1], swap)
