"""POGEMA-exact multi-agent grid environment in pure JAX (pogema 1.4.0 semantics).

One episode per function; batches come from ``jax.vmap``. ``EnvConfig`` is static (hashable):
``jax.jit(step, static_argnums=0)``.

Step order (as ``pogema.envs`` does it):

1. move the active agents with the configured collision system;
2. ``was_on_goal = on_goal & active`` (pogema's name; reported as ``StepInfo.on_goal``);
3. on-target rule: ``finish`` hides agents on their goal (inactive, occupy nothing from the next
   step, keep reporting the goal cell), ``restart`` hands out the next goal of ``goal_queue``,
   ``nothing`` does nothing;
4. time limit: ``truncated`` once ``step >= max_episode_steps``; ``done = all(terminated) | truncated``.

Steps after ``done`` are no-ops (state unchanged, ``StepInfo`` all False except ``done``).

Collision systems (verified step for step against pogema, see tests/test_env_parity.py):

* ``priority``: agents move sequentially in index order; agent i moves iff its target is free of
  obstacles and not occupied at that instant (lower indices already moved). Solved as an exact
  vectorised fixed point (``_move_priority``; the literal ``lax.scan`` over agents,
  ``_move_priority_scan``, is kept as the tested reference: ~100x slower for a single episode).
* ``block_both``: agent i moves iff its target is free of obstacles, not the current cell of any
  active agent and targeted by no other active agent. One shot.
* ``soft`` (MAPF-GPT's): movers = active agents with action != 0 and a non-obstacle target; an edge
  swap between two movers blocks both; then among movers targeting one cell only the lowest index
  keeps moving; then, to a fixed point, a mover whose target holds a staying agent stays. Following in
  any index order and rotations of cycles of length >= 3 are allowed; there is never an overlap.

Implementation: one small-integer H x W grid per step (``_move``; uint8 up to 126 agents) holds the
obstacles and the occupants, and the soft / block_both rules scatter their claims onto it; on CPU a
step's cost is mostly these grid passes (experiments/bench/env_step.py, tests/test_env_collision_grid.py).

Out-of-range actions inside jit are treated as wait (0) and flagged in ``StepInfo.invalid_action``;
use ``check_actions`` on the host to reject them instead. Cells outside the (possibly padded)
obstacle array behave as obstacles, as pogema's border ring does.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from jax import lax

from steam_jax.types import NUM_ACTIONS, Array, EnvState, StepInfo, Task

COLLISION_SYSTEMS = ("soft", "priority", "block_both")
ON_TARGET_MODES = ("nothing", "finish", "restart")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static environment configuration (hashable; pass as a static jit argument).

    Attributes:
      collision_system: 'soft' (default, MAPF-GPT / pogema-benchmark), 'priority' or 'block_both'.
      on_target: 'nothing' (default; agents stay, episode ends when all are on goal at once),
        'finish' (agents disappear on arrival) or 'restart' (lifelong: next goal of the queue).
      max_episode_steps: time limit T (steps).
      obs_radius: observation radius r (cells); the window is (2r+1)^2. The env itself does not
        build observations; the runner/policies and ``metrics.local_agent_density`` use it.
    """

    collision_system: str = "soft"
    on_target: str = "nothing"
    max_episode_steps: int = 128
    obs_radius: int = 5

    def __post_init__(self):
        if self.collision_system not in COLLISION_SYSTEMS:
            raise ValueError(
                f"collision_system must be one of {COLLISION_SYSTEMS}, got {self.collision_system!r}")
        if self.on_target not in ON_TARGET_MODES:
            raise ValueError(f"on_target must be one of {ON_TARGET_MODES}, got {self.on_target!r}")
        if isinstance(self.max_episode_steps, bool) or not isinstance(self.max_episode_steps, (int, np.integer)) \
                or self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be an int >= 1, got {self.max_episode_steps!r}")
        if isinstance(self.obs_radius, bool) or not isinstance(self.obs_radius, (int, np.integer)) \
                or not 1 <= self.obs_radius <= 128:
            raise ValueError(f"obs_radius must be an int in 1..128 (pogema's range), got {self.obs_radius!r}")


# ----------------------------------------------------------------------------------------------
# host-side validation


def check_actions(actions, num_agents: int) -> np.ndarray:
    """Host-side check of an action array. Returns it as ``int32``.

    Args:
      actions: (..., num_agents) integers in 0..4 (wait, up, down, left, right).
      num_agents: N.
    Raises:
      ValueError: wrong shape, non-integer dtype, or a value outside 0..4.
    """
    a = np.asarray(actions)
    if a.ndim < 1 or a.shape[-1] != num_agents:
        raise ValueError(f"actions must have shape (..., {num_agents}), got {a.shape}")
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"actions must be integers, got dtype {a.dtype}")
    bad = (a < 0) | (a >= NUM_ACTIONS)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"actions must be in 0..{NUM_ACTIONS - 1}; got {int(a[idx])} at index {idx}")
    return a.astype(np.int32)


def check_task(config: EnvConfig, task: Task) -> None:
    """Host-side check of a single-episode ``Task`` before anything is jitted.

    Raises ValueError naming the problem: shapes/dtypes, starts or goals outside the map or on
    obstacles, two agents starting on one cell, or (restart mode) a goal queue with G < 2.
    """
    obst = np.asarray(task.obstacles)
    starts = np.asarray(task.starts)
    goals = np.asarray(task.goals)
    if obst.ndim != 2 or obst.dtype != np.bool_:
        raise ValueError(f"task.obstacles must be a (H, W) bool array, got {obst.dtype} {obst.shape}")
    if starts.ndim != 2 or starts.shape[1] != 2 or not np.issubdtype(starts.dtype, np.integer):
        raise ValueError(f"task.starts must be (N, 2) integers, got {starts.dtype} {starts.shape}")
    n = starts.shape[0]
    if goals.ndim != 3 or goals.shape[0] != n or goals.shape[2] != 2 or goals.shape[1] < 1:
        raise ValueError(f"task.goals must be (N={n}, G>=1, 2), got {goals.shape}")
    h, w = obst.shape
    for name, xy in (("starts", starts), ("goals", goals.reshape(-1, 2))):
        inside = (xy[:, 0] >= 0) & (xy[:, 0] < h) & (xy[:, 1] >= 0) & (xy[:, 1] < w)
        if not inside.all():
            raise ValueError(f"task.{name} has cells outside the {h}x{w} map: {xy[~inside][:3].tolist()}")
        if obst[xy[:, 0], xy[:, 1]].any():
            raise ValueError(f"task.{name} has cells on obstacles: {xy[obst[xy[:, 0], xy[:, 1]]][:3].tolist()}")
    if len({(int(r), int(c)) for r, c in starts}) != n:
        raise ValueError("task.starts must be pairwise distinct (two agents cannot share a cell)")
    if config.on_target == "restart" and goals.shape[1] < 2:
        raise ValueError("on_target='restart' needs a goal sequence task.goals (N, G, 2) with G >= 2 "
                         "(G = max_episode_steps + 1 always suffices; see pogema_bridge)")
    if config.on_target != "restart" and goals.shape[1] != 1:
        raise ValueError(f"on_target={config.on_target!r} uses only goals[:, 0]; expected G == 1, "
                         f"got G = {goals.shape[1]}")


# ----------------------------------------------------------------------------------------------
# reset / step


def reset(config: EnvConfig, task: Task) -> EnvState:
    """Initial state of one episode (pogema's state right after ``reset()``).

    Args:
      config: static ``EnvConfig``.
      task: ``Task`` with obstacles (H, W), starts (N, 2), goals (N, G, 2).
    """
    del config
    n = task.starts.shape[0]
    goal_queue = jnp.asarray(task.goals, jnp.int32)
    return EnvState(
        obstacles=jnp.asarray(task.obstacles, bool),
        positions=jnp.asarray(task.starts, jnp.int32),
        goals=goal_queue[:, 0],
        goal_queue=goal_queue,
        goal_index=jnp.zeros((n,), jnp.int32),
        active=jnp.ones((n,), bool),
        step=jnp.int32(0),
        done=jnp.bool_(False),
        streak_start=jnp.full((n,), -1, jnp.int32),
        arrived_step=jnp.full((n,), -1, jnp.int32),
        num_arrivals=jnp.zeros((n,), jnp.int32),
        map_shape=jnp.asarray(task.map_shape, jnp.int32),
    )


def _index_dtype(n: int):
    """Smallest integer dtype for the values 0..n of a per-cell grid.

    The per-step H x W grids are the main cost of a step on CPU (every scatter copies or fills the
    whole grid), and it scales with their bytes, hence uint8 where the values fit.
    """
    return jnp.uint8 if n < 2 ** 8 else (jnp.int16 if n < 2 ** 15 else jnp.int32)


def _index_grid(cells, mask, hw, n):
    """(hw,) lowest agent index with ``mask`` whose cell is ``cells``, n where there is none."""
    dt = _index_dtype(n)
    return jnp.full((hw,), n, dt).at[jnp.where(mask, cells, hw)].min(jnp.arange(n, dtype=dt), mode="drop")


def _move_priority(free_t, t_flat, p_flat, active, is_move, occupant, grid):
    """pogema's sequential priority rule, solved as a fixed point over agents (vectorised).

    At its turn agent i finds its target t_i occupied iff (A) a lower index j already moved into t_i,
    or (B) t_i's current occupant k has not left: k > i (not processed yet) or k < i and k stayed.
    Both only depend on lower indices, so the equations have one solution, reached by iterating them
    (Jacobi) for at most the depth of that dependency chain; stopping at the first round without a
    change is exact. Equal to ``_move_priority_scan`` (tested), much faster for one episode.
    """
    n = p_flat.shape[0]
    hw = grid.shape[0]
    idx = jnp.arange(n, dtype=jnp.int32)
    base = active & is_move & free_t
    k = occupant
    kk = jnp.minimum(k, n - 1)
    k_after = (k < n) & (k > idx)  # occupant processed after me: still there at my turn
    k_before = (k < n) & (k < idx)

    def resolve(m):  # a fresh claim grid each round (the claims change)
        claim = _index_grid(t_flat, m, hw, n)[t_flat].astype(jnp.int32)
        return base & ~(claim < idx) & ~k_after & ~(k_before & ~m[kk])

    def cond(c):
        _, changed, r = c
        return changed & (r <= n)

    def body(c):
        m, _, r = c
        new = resolve(m)
        return new, jnp.any(new != m), r + 1

    moved, _, _ = lax.while_loop(cond, body, (base, jnp.bool_(True), jnp.int32(0)))
    return moved


def _move_priority_scan(free_t, t_flat, p_flat, active, hw):
    """Reference: sequential moves in index order on an occupancy grid. Returns moved (N,) bool."""
    occ0 = jnp.zeros((hw,), bool).at[jnp.where(active, p_flat, hw)].set(True, mode="drop")

    def body(occ, xs):
        ok_t, t, p, act = xs
        can = act & ok_t & ~occ[t]
        # t == p for a wait / blocked target, where `can` is False and nothing changes.
        occ = occ.at[p].set(occ[p] & ~can)
        occ = occ.at[t].set(occ[t] | can)
        return occ, can

    _, moved = lax.scan(body, occ0, (free_t, t_flat, p_flat, active))
    return moved


def _move_block_both(free_t, t_flat, p_flat, active, is_move, occupant, grid):
    """One shot: target free, not anyone's current cell, targeted by exactly one agent."""
    del is_move  # a wait targets its own (occupied) cell and never moves
    n = p_flat.shape[0]
    # Count the targets on the cell grid itself: an empty cell holds n, so it reads n + (number of
    # agents aiming at it) (<= n + 5); occupied targets are ruled out by `occupant` anyway. Only
    # non-obstacle targets can be entered, and agents aiming at an obstacle or at their own (occupied)
    # cell never move anyway, so counting free targets of active agents is enough.
    cnt = grid.at[jnp.where(active & free_t, t_flat, grid.shape[0])].add(1, mode="drop")[t_flat]
    return active & free_t & (occupant == n) & (cnt.astype(jnp.int32) == n + 1)


def _move_soft(free_t, t_flat, p_flat, active, is_move, occupant, grid):
    """Swap check, lowest-index claim, then the monotone 'blocked by a stayer' fixed point."""
    n = p_flat.shape[0]
    idx = jnp.arange(n, dtype=jnp.int32)
    mover0 = active & is_move & free_t
    j = occupant                        # active agent on my target cell (n: none)
    has_j = mover0 & (j < n)
    jj = jnp.minimum(j, n - 1)
    swap = has_j & mover0[jj] & (t_flat[jj] == p_flat)
    mover = mover0 & ~swap
    # Lowest index wins a contested cell: claims are scattered onto the cell grid as 2n + 2 - i with
    # `max`; they exceed every value already there (<= n + 1), so a cell reads its best claim.
    top = 2 * n + 2
    claim = grid.at[jnp.where(mover, t_flat, grid.shape[0])].max((top - idx).astype(grid.dtype), mode="drop")
    mover = mover & (claim[t_flat].astype(jnp.int32) == top - idx)
    # After the claim every cell has <= 1 incoming mover, so only stayer chains remain to resolve.
    return _resolve_stayer_chains(mover, has_j, jj)


def _resolve_stayer_chains(mover, has_j, j):
    """Greatest fixed point of ``m = mover & ~(has_j & ~m[j])``: a mover whose target holds a stayer stays.

    Monotone: movers only ever turn into stayers; <= N rounds, usually a handful. (A fixed
    log2(N)-round pointer doubling and extra unrolled rounds were both slower on CPU: chains are
    short, and the loop stops at the first round without a change.)
    """
    n = mover.shape[0]

    def cond(c):
        m, changed, k = c
        return changed & (k < n)

    def body(c):
        m, _, k = c
        new = m & ~(has_j & ~m[j])
        return new, jnp.any(new != m), k + 1

    mover, _, _ = lax.while_loop(cond, body, (mover, jnp.bool_(True), jnp.int32(0)))
    return mover


def _move(config: EnvConfig, state: EnvState, a: Array):
    h, w = state.obstacles.shape
    hw = h * w
    n = state.positions.shape[0]
    pos = state.positions
    # pogema's MOVES (0 wait, 1 up, 2 down, 3 left, 4 right) as selects on rows and columns apart:
    # a table lookup is a gather, and ops on the trailing size-2 axis are slow on CPU
    r, c = pos[:, 0], pos[:, 1]
    tr = r + jnp.where(a == 1, -1, jnp.where(a == 2, 1, 0))
    tc = c + jnp.where(a == 3, -1, jnp.where(a == 4, 1, 0))
    inb = (tr >= 0) & (tr < h) & (tc >= 0) & (tc < w)
    p_flat = r * w + c
    t_in = jnp.where(inb, tr * w + tc, p_flat)
    active = state.active
    # One H x W grid per step: n + 1 on obstacles, the index of the active agent on its cell, n
    # elsewhere. A single gather per agent answers "obstacle?" and "who stands there?"; the collision
    # rule then scatters onto the same grid instead of filling another one (values up to 2n + 2).
    dt = _index_dtype(2 * n + 2)
    grid = jnp.where(state.obstacles.reshape(-1), n + 1, n).astype(dt)
    grid = grid.at[jnp.where(active, p_flat, hw)].set(jnp.arange(n, dtype=dt), mode="drop")
    cell = grid[t_in].astype(jnp.int32)
    free_t = inb & (cell != n + 1)
    # a non-enterable target is replaced by the agent's own cell (it cannot move there anyway)
    t_flat = jnp.where(free_t, t_in, p_flat)
    occupant = jnp.where(free_t, cell, n)   # active agent on the (free) target; n: none
    move = {"priority": _move_priority, "block_both": _move_block_both, "soft": _move_soft}
    moved = move[config.collision_system](free_t, t_flat, p_flat, active, a != 0, occupant, grid)
    moved = moved & (a != 0)
    new_r, new_c = jnp.where(moved, tr, r), jnp.where(moved, tc, c)
    blocked = active & (a != 0) & free_t & ~moved
    return (new_r, new_c), moved, blocked


_DYNAMIC = ("positions", "goals", "goal_index", "active", "step", "done", "streak_start", "arrived_step",
            "num_arrivals")


def _integer_actions(actions):
    """``actions`` unchanged if their dtype is an integer one; ValueError otherwise (a float action
    would be truncated silently by the int32 cast)."""
    dtype = getattr(actions, "dtype", None)
    if dtype is None:
        dtype = np.asarray(actions).dtype
    if not np.issubdtype(dtype, np.integer):
        raise ValueError(f"actions must be integers in 0..{NUM_ACTIONS - 1} (wait, up, down, left, right), got dtype "
                         f"{dtype}; round or cast them explicitly (a float would be truncated)")
    return actions


def step(config: EnvConfig, state: EnvState, actions: Array) -> tuple[EnvState, StepInfo]:
    """One pogema step for one episode.

    Args:
      config: static ``EnvConfig``.
      state: ``EnvState``.
      actions: (N,) integers in 0..4; other values act as wait and set ``invalid_action``. Floats
        (or bools), and another shape than (N,), are a ValueError, not truncated or broadcast (dtype
        and shape are known when traced, so this holds under jit too).
    Returns:
      (new_state, info). After ``state.done`` the state is returned unchanged.
    """
    actions = jnp.asarray(_integer_actions(actions), jnp.int32)
    if actions.shape != state.positions.shape[:1]:
        raise ValueError(f"actions must have shape (N,) = {state.positions.shape[:1]}, one per agent; got "
                         f"{actions.shape}")
    invalid = (actions < 0) | (actions >= NUM_ACTIONS)
    a = jnp.where(invalid, 0, actions)
    live = ~state.done
    s = state.step
    active = state.active

    (new_r, new_c), moved, blocked = _move(config, state, a)
    on_goal = (new_r == state.goals[:, 0]) & (new_c == state.goals[:, 1])
    new_pos = jnp.stack([new_r, new_c], axis=-1)
    was = on_goal & active                       # pogema's was_on_goal
    new_step = s + 1
    truncated = new_step >= config.max_episode_steps

    goals, goal_index, new_active = state.goals, state.goal_index, active
    if config.on_target == "finish":
        terminated = on_goal
        new_active = active & ~on_goal
        done = jnp.all(terminated) | truncated
    elif config.on_target == "nothing":
        terminated = jnp.broadcast_to(jnp.all(was), was.shape)
        done = jnp.all(was) | truncated
    else:  # restart
        terminated = jnp.zeros_like(was)
        done = truncated
        g = state.goal_queue.shape[1]
        goal_index = jnp.minimum(state.goal_index + was.astype(jnp.int32), g - 1)
        goals = jnp.take_along_axis(state.goal_queue, goal_index[:, None, None], axis=1)[:, 0]

    # metric accumulators (pogema's metric wrappers, updated with the metric step index s)
    arrived_step = jnp.where((state.arrived_step < 0) & was, s, state.arrived_step)
    # SumOfCostsAndMakespanMetric: set on (on_goal or finished) if unset; reset when off goal
    st = jnp.where((state.streak_start < 0) & (was | done), s, state.streak_start)
    st = jnp.where(~was & ~done, -1, st)

    new_state = state.replace(
        positions=new_pos,
        goals=goals,
        goal_index=goal_index,
        active=new_active,
        step=new_step,
        done=done,
        streak_start=st,
        arrived_step=arrived_step,
        num_arrivals=state.num_arrivals + was.astype(jnp.int32),
    )
    # freeze a finished episode; static fields (obstacles, goal_queue, map_shape) are not touched
    keep = lambda x, y: jnp.where(live, x, y)  # noqa: E731
    new_state = new_state.replace(**{k: keep(getattr(new_state, k), getattr(state, k)) for k in _DYNAMIC})
    info = StepInfo(
        moved=moved & live,
        blocked=blocked & live,
        on_goal=was & live,
        terminated=terminated & live,
        truncated=truncated & live,
        done=new_state.done,
        invalid_action=invalid & live,
    )
    return new_state, info


def scan_actions(config: EnvConfig, task: Task, actions: Array):
    """Reset and step through a fixed action sequence (parity tests, benchmarks, replays).

    Args:
      config: static ``EnvConfig``.
      task: one ``Task``.
      actions: (T, N) int32.
    Returns:
      (final_state, traj) with traj a dict of per-step arrays *after* each step: positions (T, N, 2),
      goals (T, N, 2), active (T, N), and the ``StepInfo`` fields moved/blocked/on_goal/terminated
      (T, N), truncated/done (T,), invalid_action (T, N). Rows after the episode ended repeat it.
    """
    state = reset(config, task)

    def body(st, a):
        st, info = step(config, st, a)
        out = {"positions": st.positions, "goals": st.goals, "active": st.active, "moved": info.moved,
               "blocked": info.blocked, "on_goal": info.on_goal, "terminated": info.terminated,
               "truncated": info.truncated, "done": info.done, "invalid_action": info.invalid_action}
        return st, out

    return lax.scan(body, state, jnp.asarray(_integer_actions(actions), jnp.int32))
