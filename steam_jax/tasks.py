"""Tasks: validated construction, native random sampling, lifelong goal sequences, batching.

Everything here is host side (numpy + scipy connected components), run once per task before
anything is jitted. Randomness: 128 bits drawn from the ``jax.random`` key (one fixed-shape call, so
no recompiles) seed a numpy PCG64 generator that makes every draw, so results are deterministic in
the key and independent of numpy's global state. Sampled tasks are *native* steam_jax tasks: they
follow the same invariants as POGEMA's generator (distinct starts, distinct goals, starts and goals
disjoint, each goal in its start's 4-connected component) but not its PCG64 stream. For tasks equal
to a given POGEMA ``GridConfig`` use ``steam_jax.pogema_bridge.task_from_grid_config``.

Shapes: obstacles (H, W) bool; starts (N, 2) int32 (row, col); goals (N, G, 2) int32 in ``Task``.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from steam_jax.maps import MapSpec, as_obstacles, check_cells, integer_cells, pad_obstacles, parse_map
from steam_jax.types import Task

__all__ = ["make_task", "sample_task", "sample_goal_sequence", "batch_tasks", "task_capacity", "components",
           "check_fixed_agents_reachable"]


def components(obstacles) -> np.ndarray:
    """4-connected components of the free cells: (H, W) int32 label, 0 on obstacles, 1.. on free cells."""
    labels, _ = ndimage.label(~np.asarray(obstacles, dtype=bool))  # default structure = 4-connectivity
    return labels.astype(np.int32)


def _as_obstacles(obstacles) -> np.ndarray:
    return obstacles.obstacles if isinstance(obstacles, MapSpec) else as_obstacles(obstacles)


def _as_spec(map_spec_or_obstacles) -> MapSpec:
    if isinstance(map_spec_or_obstacles, MapSpec):
        return map_spec_or_obstacles
    if isinstance(map_spec_or_obstacles, str):
        return parse_map(map_spec_or_obstacles)
    obs = _as_obstacles(map_spec_or_obstacles)
    return MapSpec(obs, ~obs, ~obs)


def _check_cells(obstacles: np.ndarray, cells: np.ndarray, what: str):
    """cells (..., 2): inside the map and on free cells, else ValueError naming the first bad one."""
    check_cells(obstacles, cells, what, label=lambda i: f"{what} {_index_name(cells, i)}")


def _index_name(cells: np.ndarray, flat_index: int) -> str:
    if cells.ndim == 3:
        a, g = divmod(flat_index, cells.shape[1])
        return f"of agent {a}" + (f" (goal {g})" if cells.shape[1] > 1 else "")
    return f"of agent {flat_index}"


def _first_duplicate(cells: np.ndarray):
    """(i, j) with cells[i] == cells[j], i < j, for the smallest such j; None if all rows distinct."""
    seen = {}
    for j, c in enumerate(map(tuple, cells.tolist())):
        if c in seen:
            return seen[c], j
        seen[c] = j
    return None


def make_task(obstacles, starts, goals, *, check_reachable: bool = True) -> Task:
    """Build a validated ``Task`` from host data.

    Args:
      obstacles: (H, W) bool or 0/1 (True = obstacle), or a ``MapSpec``.
      starts: (N, 2) int (row, col).
      goals: (N, 2) int, or (N, G, 2) goal sequences (lifelong/restart tasks).
      check_reachable: require every goal to lie in its start's 4-connected component.
    Returns:
      ``Task`` with obstacles (H, W) bool, starts (N, 2) int32, goals (N, G, 2) int32, map_shape (2,).
    Raises:
      ValueError: bad shapes, N mismatch, start/goal outside the map or on an obstacle, duplicate
        starts, duplicate (first) goals, unreachable goal.
    """
    obs = _as_obstacles(obstacles)
    starts = integer_cells("starts", starts)
    goals = integer_cells("goals", goals)
    if starts.ndim != 2 or starts.shape[1] != 2 or starts.shape[0] == 0:
        raise ValueError(f"starts must be (N, 2) with N >= 1, got shape {starts.shape}")
    if goals.ndim == 2:
        goals = goals[:, None, :]
    if goals.ndim != 3 or goals.shape[2] != 2 or goals.shape[1] == 0:
        raise ValueError(f"goals must be (N, 2) or (N, G, 2) with G >= 1, got shape {goals.shape}")
    if goals.shape[0] != starts.shape[0]:
        raise ValueError(f"starts has {starts.shape[0]} agents but goals has {goals.shape[0]}")
    starts = starts.astype(np.int64)
    goals = goals.astype(np.int64)
    _check_cells(obs, starts, "start")
    _check_cells(obs, goals, "goal")
    dup = _first_duplicate(starts)
    if dup:
        raise ValueError(f"duplicate starts: agents {dup[0]} and {dup[1]} both start at {starts[dup[1]].tolist()}")
    dup = _first_duplicate(goals[:, 0])
    if dup:
        raise ValueError(f"duplicate goals: agents {dup[0]} and {dup[1]} both have goal {goals[dup[1], 0].tolist()}")
    if check_reachable:
        lab = components(obs)
        ls = lab[starts[:, 0], starts[:, 1]]
        lg = lab[goals[..., 0], goals[..., 1]]
        bad = lg != ls[:, None]
        if bad.any():
            a, g = np.argwhere(bad)[0]
            raise ValueError(
                f"goal {goals[a, g].tolist()} of agent {a}{'' if goals.shape[1] == 1 else f' (goal {g})'} "
                f"is unreachable from its start {starts[a].tolist()} (different 4-connected component)"
            )
    return Task(
        obstacles=jnp.asarray(obs, dtype=bool),
        starts=jnp.asarray(starts, dtype=jnp.int32),
        goals=jnp.asarray(goals, dtype=jnp.int32),
        map_shape=jnp.asarray(obs.shape, dtype=jnp.int32),
    )


def check_fixed_agents_reachable(map_text: str, name: str | None = None) -> None:
    """A map that fixes its agents with letters (start ``a``, goal ``A``, ...): every goal must lie in
    its start's 4-connected component, else ``ValueError`` naming the map, the agent (index in
    POGEMA's order, which sorts the letters, and its letter) and both cells. POGEMA itself accepts such
    a map and the agent can then never arrive. Maps without letters pass (POGEMA samples reachable
    pairs for them)."""
    letters = sorted({ch.lower() for ch in map_text if ("a" <= ch <= "z") or ("A" <= ch <= "Z")})
    if not letters:  # cheap exit: most maps have no letters
        return
    spec = parse_map(map_text, name=name)
    lab = components(spec.obstacles)
    for i, (st, gl) in enumerate(zip(spec.starts.tolist(), spec.goals.tolist())):
        if lab[st[0], st[1]] != lab[gl[0], gl[1]]:
            where = "" if name is None else f"map {name!r}: "
            raise ValueError(
                f"{where}agent {i} ('{letters[i]}'): its goal '{letters[i].upper()}' at (row {gl[0]}, col {gl[1]}) "
                f"is unreachable from its start '{letters[i]}' at (row {st[0]}, col {st[1]}) "
                "(different 4-connected component)"
            )


def _host_rng(key) -> np.random.Generator:
    """A numpy generator seeded by 128 bits drawn from ``key`` (one fixed-shape jax call per task).

    Keeps sampling deterministic in the jax key while avoiding a jax compile per new array shape.
    """
    return np.random.default_rng(np.asarray(jax.random.bits(key, (4,), jnp.uint32)).astype(np.uint64))


def _rank_in_group(groups: np.ndarray) -> np.ndarray:
    """For a sequence of group ids, how many earlier entries share each entry's group (0-based)."""
    n = len(groups)
    if n == 0:
        return np.zeros(0, np.int64)
    order = np.argsort(groups, kind="stable")
    g_sorted = groups[order]
    first = np.r_[0, np.flatnonzero(g_sorted[1:] != g_sorted[:-1]) + 1]
    run_start = np.repeat(first, np.diff(np.r_[first, n]))
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n) - run_start
    return rank


def task_capacity(map_spec_or_obstacles) -> int:
    """Largest ``num_agents`` ``sample_task`` accepts on this map.

    Per 4-connected component: ``min(#start-eligible, #goal-eligible, #eligible // 2)`` (each agent
    needs its own start-eligible cell and a different goal-eligible cell in the same component);
    summed over components.
    """
    return int(_capacities(_as_spec(map_spec_or_obstacles))[-1].sum())


def _capacities(spec: MapSpec):
    lab = components(spec.obstacles).ravel()
    ncomp = int(lab.max())
    s_ok = spec.start_ok.ravel()
    g_ok = spec.goal_ok.ravel()
    count = lambda m: np.bincount(lab[m], minlength=ncomp + 1)
    n_s, n_g, n_any = count(s_ok), count(g_ok), count(s_ok | g_ok)
    cap = np.minimum(np.minimum(n_s, n_g), n_any // 2)
    cap[0] = 0  # label 0 = obstacles
    return lab, s_ok, g_ok, n_g, cap


def sample_task(key, map_spec_or_obstacles, num_agents: int, *, num_goals: int = 1) -> Task:
    """Sample a random task (host side, numpy, deterministic in the ``jax.random`` key).

    Invariants: starts distinct, goals distinct, starts and goals disjoint (so start != goal), each
    goal in its start's 4-connected component, starts on ``start_ok`` and goals on ``goal_ok`` cells.

    Procedure (deterministic in ``key``): (1) a random permutation of the cells; walking it over the
    start-eligible cells, a cell is taken while its component holds fewer than its capacity (see
    ``task_capacity``) until ``num_agents`` are taken: this fixes how many agents each component
    gets; (2) in the same order, each component's starts are chosen among its start-eligible cells,
    using cells that are also goal-eligible only as long as enough goal cells remain; (3) a second
    permutation picks each component's goals among its remaining goal-eligible cells and pairs them
    with that component's agents in order. Agent ``i`` is the i-th start of the first walk. On a map
    where all cells are eligible and one component is large enough, starts are a uniformly random
    ordered subset and goals a uniformly random subset of the remaining cells.

    Args:
      key: jax.random key.
      map_spec_or_obstacles: ``MapSpec`` (honours start_ok/goal_ok), map string, or (H, W) bool grid.
      num_agents: N >= 1.
      num_goals: G; G > 1 appends ``sample_goal_sequence`` goals (restart/lifelong tasks).
    Returns:
      ``Task``: starts (N, 2), goals (N, G, 2) int32.
    Raises:
      ValueError: num_agents < 1 or larger than the map's capacity; a MapSpec with fixed lettered
        agents (use ``make_task(spec.obstacles, spec.starts, spec.goals)``).
    """
    spec = _as_spec(map_spec_or_obstacles)
    if spec.starts is not None:
        raise ValueError(
            "this map fixes its agents with letters; build its task with "
            "make_task(spec.obstacles, spec.starts, spec.goals) instead of sampling"
        )
    if int(num_agents) != num_agents or num_agents < 1:
        raise ValueError(f"num_agents must be a positive integer, got {num_agents!r}")
    if int(num_goals) != num_goals or num_goals < 1:
        raise ValueError(f"num_goals must be a positive integer, got {num_goals!r}")
    n = int(num_agents)
    lab, s_ok, g_ok, n_g, cap = _capacities(spec)
    if cap.sum() < n:
        raise ValueError(
            f"num_agents={n} exceeds this map's capacity of {int(cap.sum())} agents (each agent needs a "
            "start-eligible cell and a distinct goal-eligible cell in the same 4-connected component)"
        )
    h, w = spec.shape
    k_cells, k_seq = jax.random.split(key)
    rng = _host_rng(k_cells)
    order = rng.permutation(h * w)

    # (1) agents per component.
    s_cells = order[s_ok[order]]
    s_comp = lab[s_cells]
    taken = _rank_in_group(s_comp) < cap[s_comp]
    first_n = np.flatnonzero(taken)[:n]
    n_k = np.bincount(s_comp[first_n], minlength=len(cap))

    # (2) starts: a cell eligible for both may be a start only while the component keeps >= n_k goal cells.
    both = g_ok[s_cells]
    b_rank = np.where(both, _rank_in_group(np.where(both, s_comp, -1)), 0)
    usable = ~both | (b_rank < (n_g - n_k)[s_comp])
    use_rank = np.where(usable, _rank_in_group(np.where(usable, s_comp, -1)), 0)
    chosen = usable & (use_rank < n_k[s_comp])
    start_cells = s_cells[chosen]  # walk order = agent order
    assert len(start_cells) == n

    # (3) goals among the remaining goal-eligible cells of each component.
    is_start = np.zeros(h * w, bool)
    is_start[start_cells] = True
    order_g = rng.permutation(h * w)
    g_cells = order_g[g_ok[order_g] & ~is_start[order_g]]
    g_comp = lab[g_cells]
    g_take = _rank_in_group(g_comp) < n_k[g_comp]
    goal_cells, goal_comp = g_cells[g_take], g_comp[g_take]
    agent_comp = lab[start_cells]
    # Pair the j-th agent of a component with the j-th goal drawn in it.
    a_sorted = np.lexsort((_rank_in_group(agent_comp), agent_comp))
    g_sorted = np.lexsort((_rank_in_group(goal_comp), goal_comp))
    goal_of_agent = np.empty(n, np.int64)
    goal_of_agent[a_sorted] = goal_cells[g_sorted]

    starts = np.stack(np.divmod(start_cells, w), axis=-1)
    goals = np.stack(np.divmod(goal_of_agent, w), axis=-1)
    if num_goals > 1:
        seq = np.asarray(sample_goal_sequence(k_seq, spec.obstacles, goals, int(num_goals), goal_ok=spec.goal_ok))
    else:
        seq = goals[:, None, :]
    return Task(
        obstacles=jnp.asarray(spec.obstacles, dtype=bool),
        starts=jnp.asarray(starts, dtype=jnp.int32),
        goals=jnp.asarray(seq, dtype=jnp.int32),
        map_shape=jnp.asarray(spec.shape, dtype=jnp.int32),
    )


def sample_goal_sequence(key, obstacles, goals, length: int, *, goal_ok=None) -> jax.Array:
    """Goal sequences for lifelong (``on_target='restart'``) tasks, generated natively.

    ``out[:, 0] = goals``; ``out[:, k + 1]`` is uniform over the cells of the agent's 4-connected
    component (restricted to ``goal_ok`` if given) except ``out[:, k]`` - POGEMA's restart rule
    (new goal uniform over the component, excluding the cell just reached), drawn from ``key``
    instead of POGEMA's per-agent numpy streams.

    Args:
      key: jax.random key.
      obstacles: (H, W) bool (or a MapSpec).
      goals: (N, 2) int first goals (free cells).
      length: G >= 1, number of goals per agent.
      goal_ok: optional (H, W) bool eligibility mask for the later goals.
    Returns:
      (N, G, 2) int32.
    Raises:
      ValueError: bad shapes, a goal outside the map / on an obstacle, or an agent whose component
        has fewer than two eligible cells (no next goal exists) when G > 1.
    """
    obs = _as_obstacles(obstacles)
    goals = np.asarray(goals)
    if goals.ndim != 2 or goals.shape[1] != 2 or goals.shape[0] == 0:
        raise ValueError(f"goals must be (N, 2) with N >= 1, got shape {goals.shape}")
    goals = goals.astype(np.int64)
    if int(length) != length or length < 1:
        raise ValueError(f"length must be a positive integer, got {length!r}")
    _check_cells(obs, goals, "goal")
    length = int(length)
    n = goals.shape[0]
    h, w = obs.shape
    out = np.empty((n, length, 2), np.int64)
    out[:, 0] = goals
    if length == 1:
        return jnp.asarray(out, jnp.int32)
    ok = ~obs if goal_ok is None else (np.asarray(goal_ok, bool) & ~obs)
    if ok.shape != obs.shape:
        raise ValueError(f"goal_ok has shape {ok.shape}, obstacles have {obs.shape}")
    lab = components(obs).ravel()
    cand = np.flatnonzero(ok.ravel())
    cand = cand[np.argsort(lab[cand], kind="stable")]  # candidate cells grouped by component
    sizes = np.bincount(lab[cand], minlength=lab.max() + 1)
    offsets = np.r_[0, np.cumsum(sizes)[:-1]]
    pos_in_list = np.full(h * w, -1, np.int64)
    pos_in_list[cand] = np.arange(len(cand)) - offsets[lab[cand]]

    comp = lab[goals[:, 0] * w + goals[:, 1]]
    m = sizes[comp]
    cur = pos_in_list[goals[:, 0] * w + goals[:, 1]]  # -1 if the first goal is not eligible
    excl0 = cur >= 0
    need = np.where(length > 2, 2, 1 + excl0)  # cells needed so that every draw has a choice
    if np.any(m < need):
        a = int(np.argmax(m < need))
        raise ValueError(
            f"agent {a}'s component has {int(m[a])} eligible goal cell(s); this goal sequence needs at least {int(need[a])}"
        )
    rng = _host_rng(key)
    # First draw excludes the first goal only if it is in the candidate list; later draws always do.
    r0 = rng.integers(0, m - excl0)
    rest = rng.integers(0, m - 1, size=(length - 2, n)) if length > 2 else np.zeros((0, n), np.int64)
    draws = np.concatenate([r0[None], rest], axis=0)
    for k in range(length - 1):  # loop over goal index (sequential by definition), vectorised over agents
        j = draws[k].astype(np.int64)
        j = j + ((cur >= 0) & (j >= cur))
        cur = j
        cell = cand[offsets[comp] + j]
        out[:, k + 1, 0], out[:, k + 1, 1] = np.divmod(cell, w)
    return jnp.asarray(out, jnp.int32)


def batch_tasks(tasks: Sequence[Task], shape: Sequence[int] | None = None) -> Task:
    """Stack single-episode tasks (possibly of different map sizes) along a new leading batch axis.

    Obstacles are padded on the bottom/right with obstacles to ``shape`` (default: the largest
    (H, W) among ``tasks``; a smaller ``shape`` raises ValueError); ``map_shape``
    keeps each task's own size. All tasks need the same N and the same G.

    Returns:
      ``Task`` with obstacles (B, Hmax, Wmax), starts (B, N, 2), goals (B, N, G, 2), map_shape (B, 2).
    """
    tasks = list(tasks)
    if not tasks:
        raise ValueError("batch_tasks needs at least one task")
    for i, t in enumerate(tasks):
        if np.ndim(t.obstacles) != 2 or np.ndim(t.starts) != 2 or np.ndim(t.goals) != 3:
            raise ValueError(f"task {i} is not a single-episode task (obstacles {np.shape(t.obstacles)}, "
                             f"starts {np.shape(t.starts)}, goals {np.shape(t.goals)})")
    n0, g0 = np.shape(tasks[0].starts)[0], np.shape(tasks[0].goals)[1]
    for i, t in enumerate(tasks):
        n, g = np.shape(t.starts)[0], np.shape(t.goals)[1]
        if n != n0:
            raise ValueError(f"batch_tasks needs the same number of agents: task 0 has {n0}, task {i} has {n}")
        if g != g0:
            raise ValueError(f"batch_tasks needs the same goal-sequence length G: task 0 has {g0}, task {i} has {g}")
    if shape is None:
        shape = (max(np.shape(t.obstacles)[0] for t in tasks), max(np.shape(t.obstacles)[1] for t in tasks))
    hmax, wmax = (int(x) for x in shape)
    return Task(
        obstacles=jnp.asarray(np.stack([pad_obstacles(np.asarray(t.obstacles), (hmax, wmax)) for t in tasks])),
        starts=jnp.asarray(np.stack([np.asarray(t.starts) for t in tasks]), jnp.int32),
        goals=jnp.asarray(np.stack([np.asarray(t.goals) for t in tasks]), jnp.int32),
        map_shape=jnp.asarray(np.stack([np.asarray(t.map_shape) for t in tasks]), jnp.int32),
    )
