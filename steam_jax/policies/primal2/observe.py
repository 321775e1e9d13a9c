"""PRIMAL2's observation (``Primal2Observer``) as pure, jittable JAX, vectorised over agents.

Ports ``Primal2Observer._get`` of PRIMAL2 (Damani et al. 2021, github.com/marmotlab/PRIMAL2); every
channel, quirk and decision is in docs/primal2.md "Observation".

Per agent: ``maps`` (11, 11, 11) float32, channels first, window cell (i, j) = world cell
(row - 5 + i, col - 5 + j), and ``vector`` [dx, dy, mag] float32. Channels:

  0 positions (own and other agents), 1 own goal, 2 visible agents' goals clamped to the window,
  3 obstacles (off-map = 1), 4 rank-normalised cost-to-go, 5 blocking (+1/0/-1 at corridor entries
  within 2 moves), 6/7 corridor deltas (row, col), 8-10 the other agents' predicted occupancy at
  t+1..t+3 (sums).

Entry points:

* :func:`observe` - the host-side entry: validates its input (ValueError), computes
  unit BFS fields when none are given and the corridor tables, then runs the jitted kernel.
* :func:`observe_from_tables` - the jittable kernel the policy calls every step with the corridor
  tables it computed once per episode (:func:`steam_jax.policies.primal2.corridor_tables`).
  Everything global (occupancy, per-corridor blocking scans, future-occupancy sums) is computed
  once per call and gathered per agent; nothing loops over agents in Python.
* :func:`history_init` / :func:`history_update` / :func:`history_last` - the 30-entry position
  history reduced to what the observer needs (last distinct position, stillness).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from steam_jax import cost2go
from steam_jax.maps import as_obstacles, check_cells, integer_cells
from steam_jax.policies.primal2.corridors import CorridorTables, corridor_tables
from steam_jax.types import Array

OBS_SIZE = 11
RADIUS = OBS_SIZE // 2
NUM_FUTURE_STEPS = 3
NUM_CHANNELS = 8 + NUM_FUTURE_STEPS
#: ``mag`` of the goal vector is clipped here (official constant).
MAG_CLIP = 60.0
#: Official ``position_history`` length.
HISTORY_LEN = 30

_DIRS = ((0, 1), (1, 0), (-1, 0), (0, -1))
_LOCAL = NUM_FUTURE_STEPS  # the future-occupancy prediction stays within this Manhattan radius
_LW = 2 * _LOCAL + 1


def _candidate_offsets():
    """The cells reachable in 1 or 2 moves (own cell excluded) and how to reach them.

    Returns (offsets (12, 2), via (12, 2)): ``via`` are the indices (into ``_DIRS``) of the first
    moves through which the cell is reachable (-1 = unused); distance-1 cells have via = (d, -1)
    and need only themselves to be free.
    """
    offs, via = [], []
    for d, (dr, dc) in enumerate(_DIRS):
        offs.append((dr, dc))
        via.append((-1, -1))
    two = {}
    for d1, (a, b) in enumerate(_DIRS):
        for (c, e) in _DIRS:
            o = (a + c, b + e)
            if o == (0, 0):
                continue
            two.setdefault(o, set()).add(d1)
    for o in sorted(two):
        ds = sorted(two[o])
        offs.append(o)
        via.append((ds[0], ds[1] if len(ds) > 1 else -1))
    return np.array(offs, np.int32), np.array(via, np.int32)


_CAND_OFF, _CAND_VIA = _candidate_offsets()  # (12, 2) each


def _gather_window(field: Array, centers: Array, radius: int, fill) -> Array:
    """Per-agent square windows of per-agent grids: field (N, H, W), centers (N, 2) ->
    (N, 2r+1, 2r+1), ``fill`` off the map."""
    n, h, w = field.shape
    off = jnp.arange(-radius, radius + 1, dtype=jnp.int32)
    rr = centers[:, 0, None, None] + off[None, :, None]
    cc = centers[:, 1, None, None] + off[None, None, :]
    inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    vals = field[jnp.arange(n)[:, None, None], jnp.clip(rr, 0, h - 1), jnp.clip(cc, 0, w - 1)]
    return jnp.where(inside, vals, fill)


def _crop(grid: Array, centers: Array, radius: int, fill) -> Array:
    """Windows of one shared grid (..., H, W) around each center -> (N, ..., 2r+1, 2r+1)."""
    lead = grid.ndim - 2
    pad = [(0, 0)] * lead + [(radius, radius), (radius, radius)]
    gp = jnp.pad(grid, pad, constant_values=fill)
    size = 2 * radius + 1

    def one(c):
        start = (0,) * lead + (c[0], c[1])
        return jax.lax.dynamic_slice(gp, start, grid.shape[:lead] + (size, size))

    return jax.vmap(one)(centers)


def _rank_normalise(v: Array) -> Array:
    """Channel 4: values > 0 -> dense rank among the distinct positive values / K.

    v: (N, 11, 11) raw window (-1 obstacle / off-map / unreachable, 0 goal).
    """
    n = v.shape[0]
    flat = v.reshape(n, -1)
    cells = flat.shape[1]
    pos = flat > 0
    key = jnp.where(pos, flat, jnp.inf)
    perm = jnp.broadcast_to(jnp.arange(cells, dtype=jnp.int32), key.shape)
    s, perm = jax.lax.sort((key, perm), dimension=1, num_keys=1)
    first = jnp.concatenate([jnp.ones((n, 1), bool), s[:, 1:] != s[:, :-1]], axis=1) & jnp.isfinite(s)
    dense = jnp.cumsum(first, axis=1)  # 1-based dense rank at each sorted position
    k = jnp.maximum(dense[:, -1:], 1).astype(jnp.float32)  # number of distinct positive values
    rank = jnp.zeros_like(dense).at[jnp.arange(n)[:, None], perm].set(dense)
    out = jnp.where(pos, rank.astype(jnp.float32) / k, flat)
    return out.reshape(v.shape)


def _local_tables():
    """Static neighbour / predecessor indices of the flattened 7x7 neighbourhood (+1 sentinel)."""
    nbr = np.full((_LW * _LW, 4), _LW * _LW, np.int32)
    pred = np.full((_LW * _LW, 4), _LW * _LW, np.int32)
    for i in range(_LW):
        for j in range(_LW):
            for d, (dr, dc) in enumerate(_DIRS):
                if 0 <= i + dr < _LW and 0 <= j + dc < _LW:
                    nbr[i * _LW + j, d] = (i + dr) * _LW + (j + dc)
                if 0 <= i - dr < _LW and 0 <= j - dc < _LW:
                    pred[i * _LW + j, d] = (i - dr) * _LW + (j - dc)
    return nbr, pred


_NBR, _PRED = _local_tables()


def _future_local(f_win: Array, g_win: Array, goal_rel: Array) -> Array:
    """Predicted occupancy of one agent in its own 7x7 neighbourhood.

    f_win / g_win: (7, 7) cost-to-go to the current / next goal around the agent (inf off-map,
    unreachable, obstacles). goal_rel: (2,) goal - position. Returns (3, 7, 7) bool.

    Successors of a cell v (value J(v)): the neighbours u with J(u) + 1 == J(v) (the official
    rule; on a unit BFS field every reachable non-goal cell has one). Where there is none, which
    happens only on weighted (STEAM-corrected) fields when the best next cell costs more than 1 to
    enter, the neighbours with the smallest finite J below J(v) (steepest descent, as
    ``cost2go.greedy_actions``). The goal (and an unreachable cell) has no successor.
    """
    size = _LW * _LW
    pad_f = jnp.concatenate([f_win.reshape(size), jnp.full((1,), jnp.inf, f_win.dtype)])
    pad_g = jnp.concatenate([g_win.reshape(size), jnp.full((1,), jnp.inf, g_win.dtype)])

    def succ_info(f):
        fn = f[_NBR]  # (49, 4)
        here = f[:size, None]
        unit = jnp.isfinite(fn) & (fn + 1 == here)
        has_unit = jnp.any(unit, axis=1)
        mins = jnp.min(fn, axis=1)
        has_desc = jnp.isfinite(mins) & (mins < f[:size])
        desc = (fn == mins[:, None]) & has_desc[:, None]
        succ = jnp.where(has_unit[:, None], unit, desc)
        return has_unit | has_desc, jnp.concatenate([succ, jnp.zeros((1, 4), bool)])

    d_idx = jnp.arange(4)[None, :]

    def step(front, succ):  # front (50,) with front[-1] False
        nxt = jnp.any(front[_PRED] & succ[_PRED, d_idx], axis=1)
        return jnp.concatenate([nxt, jnp.zeros((1,), bool)])

    has_f, succ_f = succ_info(pad_f)
    has_g, succ_g = succ_info(pad_g)
    has_f = jnp.concatenate([has_f, jnp.ones((1,), bool)])
    has_g = jnp.concatenate([has_g, jnp.ones((1,), bool)])
    centre = jnp.zeros((size + 1,), bool).at[_LOCAL * _LW + _LOCAL].set(True)
    g_in = jnp.all(jnp.abs(goal_rel) <= _LOCAL)
    g_cell = jnp.where(g_in, (goal_rel[0] + _LOCAL) * _LW + goal_rel[1] + _LOCAL, size)
    g_mask = jnp.zeros((size + 1,), bool).at[g_cell].set(True).at[size].set(False)
    # phase 0: own field; 1: next goal's field from the goal; 2: stopped (repeat the last cells).
    phase = jnp.where(jnp.isfinite(pad_f[_LOCAL * _LW + _LOCAL]), 0, 2)

    def body(carry, _):
        front, last, phase = carry
        switch = (phase == 0) & jnp.any(front & ~has_f)
        front = jnp.where(switch, g_mask, front)
        phase = jnp.where(switch, jnp.where(g_in, 1, 2), phase)
        phase = jnp.where((phase == 1) & jnp.any(front & ~has_g), 2, phase)
        nxt = jnp.where(phase == 2, last, step(front, jnp.where(phase == 1, succ_g, succ_f)))
        return (nxt, nxt, phase), nxt

    _, outs = jax.lax.scan(body, (centre, centre, phase), None, length=NUM_FUTURE_STEPS)
    return outs[:, :size].reshape(NUM_FUTURE_STEPS, _LW, _LW)


def observe_from_tables(
    tables: CorridorTables,
    obstacles: Array,
    positions: Array,
    goals: Array,
    last_positions: Array,
    still: Array,
    fields: Array,
    next_fields: Array,
    active: Array | None = None,
) -> tuple[Array, Array]:
    """PRIMAL2 observations of every agent (pure JAX; jit and vmap over episodes freely).

    Args:
      tables: :class:`CorridorTables` of ``obstacles`` (``corridor_tables(obstacles)``).
      obstacles: (H, W) bool.
      positions, goals, last_positions: (N, 2) int32 (row, col).
      still: (N,) bool, no distinct position in the 30-entry history.
      fields, next_fields: (N, H, W) float32 cost-to-go to the current / next goal,
        ``cost2go.UNREACHABLE`` (+inf) on obstacles and unreachable cells.
      active: optional (N,) bool; inactive agents (finished under ``on_target='finish'``) are
        invisible to the others (channels 0, 2, 5 and 8-10). Default: all active.
    Returns:
      maps (N, 11, 11, 11) float32 channels first, vectors (N, 3) float32.
    """
    obstacles = jnp.asarray(obstacles, bool)
    positions = jnp.asarray(positions, jnp.int32)
    goals = jnp.asarray(goals, jnp.int32)
    last_positions = jnp.asarray(last_positions, jnp.int32)
    still = jnp.asarray(still, bool)
    fields = jnp.asarray(fields, jnp.float32)
    next_fields = jnp.asarray(next_fields, jnp.float32)
    n = positions.shape[0]
    h, w = obstacles.shape
    hw = h * w
    act = jnp.ones((n,), bool) if active is None else jnp.asarray(active, bool)
    ids = jnp.arange(n, dtype=jnp.int32)
    pflat = positions[:, 0] * w + positions[:, 1]

    # ---- global, once per call ------------------------------------------------------------
    occ = jnp.full((hw,), -1, jnp.int32).at[jnp.where(act, pflat, hw)].set(ids, mode="drop")
    occ_grid = (occ >= 0).reshape(h, w)

    # Blocking scans: the first-hit scan reduces to "any cell fires", since the only
    # early stop (an agent on the last cell that came from inside) is the last cell anyway.
    label = tables.label.ravel()
    in_cor = label >= 0
    k_at = occ
    has = in_cor & (k_at >= 0)
    kc = jnp.clip(k_at, 0, n - 1)
    lastf = last_positions[:, 0] * w + last_positions[:, 1]
    lk, sk = lastf[kc], still[kc]
    i = tables.order.ravel()
    ln = tables.length.ravel()
    nx, pv = tables.nxt.ravel(), tables.prv.ravel()
    dead = tables.n_endpoints.ravel() == 1
    ev0 = has & (dead | (i == 0) | sk | jnp.where(i == ln - 1, lk != pv, lk == nx))
    ev1 = has & ((i == ln - 1) | sk | jnp.where(i == 0, lk != nx, lk == pv))
    tgt = jnp.where(in_cor, label, hw)
    hit = jnp.zeros((hw, 2), bool).at[tgt].max(jnp.stack([ev0, ev1], axis=-1), mode="drop")
    lab_c = jnp.clip(label, 0, hw - 1)
    side = tables.stop_side.ravel()
    cell_hit = (side >= 0) & jnp.where(side == 0, hit[lab_c, 0], hit[lab_c, 1])
    far = tables.far.ravel()
    far_occ = jnp.where(far >= 0, occ[jnp.clip(far, 0, hw - 1)], -1)

    # Future occupancy per agent in a 7x7 neighbourhood, summed over agents once.
    f_loc = _gather_window(fields, positions, _LOCAL, jnp.inf)
    g_loc = _gather_window(next_fields, positions, _LOCAL, jnp.inf)
    fut_loc = jax.vmap(_future_local)(f_loc, g_loc, goals - positions)  # (N, 3, 7, 7)
    fut_loc = fut_loc & act[:, None, None, None]
    off = jnp.arange(-_LOCAL, _LOCAL + 1, dtype=jnp.int32)
    pad = _LOCAL
    rr = positions[:, 0, None, None] + off[None, :, None] + pad
    cc = positions[:, 1, None, None] + off[None, None, :] + pad
    fut = jnp.zeros((NUM_FUTURE_STEPS, h + 2 * pad, w + 2 * pad), jnp.float32)
    fut = fut.at[:, rr, cc].add(jnp.moveaxis(fut_loc, 1, 0).astype(jnp.float32))
    fut = fut[:, pad : pad + h, pad : pad + w]

    # ---- per agent (vectorised) ------------------------------------------------------------
    r = RADIUS
    ch0 = _crop(occ_grid, positions, r, False).at[:, r, r].set(True)
    rel = goals - positions
    own_in = jnp.all(jnp.abs(rel) <= r, axis=1)
    ch1 = jnp.zeros((n, OBS_SIZE, OBS_SIZE), bool).at[
        ids, jnp.clip(rel[:, 0] + r, 0, 2 * r), jnp.clip(rel[:, 1] + r, 0, 2 * r)
    ].set(own_in)
    # Channel 2: goals of the other agents inside the window, clamped to the window.
    d = positions[None, :, :] - positions[:, None, :]  # (observer, other, 2)
    vis = act[None, :] & (ids[:, None] != ids[None, :]) & jnp.all(jnp.abs(d) <= r, axis=-1)
    g_rel = jnp.clip(goals[None, :, :] - positions[:, None, :], -r, r) + r
    ch2 = jnp.zeros((n, OBS_SIZE, OBS_SIZE), bool).at[
        jnp.broadcast_to(ids[:, None], (n, n)), g_rel[..., 0], g_rel[..., 1]
    ].max(vis)
    ch3 = _crop(obstacles, positions, r, True)
    raw = _gather_window(fields, positions, r, jnp.inf)
    ch4 = _rank_normalise(jnp.where(jnp.isfinite(raw), raw, -1.0))

    # Channels 5-7 at the 12 cells within 2 moves.
    cand = positions[:, None, :] + _CAND_OFF[None]  # (N, 12, 2)
    inside = (cand[..., 0] >= 0) & (cand[..., 0] < h) & (cand[..., 1] >= 0) & (cand[..., 1] < w)
    cflat = jnp.clip(cand[..., 0], 0, h - 1) * w + jnp.clip(cand[..., 1], 0, w - 1)
    free_flat = ~obstacles.ravel()
    c_free = inside & free_flat[cflat]
    step1 = positions[:, None, :] + jnp.asarray(_DIRS, jnp.int32)[None]  # (N, 4, 2)
    in1 = (step1[..., 0] >= 0) & (step1[..., 0] < h) & (step1[..., 1] >= 0) & (step1[..., 1] < w)
    free1 = in1 & free_flat[jnp.clip(step1[..., 0], 0, h - 1) * w + jnp.clip(step1[..., 1], 0, w - 1)]
    free1p = jnp.concatenate([free1, jnp.zeros((n, 1), bool)], axis=1)  # index -1 -> False
    via = jnp.asarray(_CAND_VIA)
    is_two = jnp.asarray(np.arange(len(_CAND_OFF)) >= 4)
    reach = c_free & jnp.where(is_two[None], free1p[:, via[:, 0]] | free1p[:, via[:, 1]], True)
    own_label = label[pflat]
    c_label = label[cflat]
    ok = reach & (c_label >= 0) & (c_label != own_label[:, None]) & (side[cflat] >= 0)
    c_two = tables.n_endpoints.ravel()[cflat] == 2
    c_far = far_occ[cflat]
    blk = jnp.where(
        cell_hit[cflat], 1.0, jnp.where(c_two & (c_far >= 0) & (c_far != ids[:, None]), -1.0, 0.0)
    )
    dl = tables.delta.reshape(hw, 2)[cflat].astype(jnp.float32)  # zero off two-endpoint stops
    widx = (_CAND_OFF[:, 0] + r) * OBS_SIZE + (_CAND_OFF[:, 1] + r)
    zeros = jnp.zeros((n, OBS_SIZE * OBS_SIZE), jnp.float32)
    ch5 = zeros.at[:, widx].set(jnp.where(ok, blk, 0.0)).reshape(n, OBS_SIZE, OBS_SIZE)
    ch6 = zeros.at[:, widx].set(jnp.where(ok, dl[..., 0], 0.0)).reshape(n, OBS_SIZE, OBS_SIZE)
    ch7 = zeros.at[:, widx].set(jnp.where(ok, dl[..., 1], 0.0)).reshape(n, OBS_SIZE, OBS_SIZE)

    # Channels 8-10: the global sum minus the agent's own prediction (at the window's centre).
    ch8 = _crop(fut, positions, r, 0.0)
    lo = r - _LOCAL
    ch8 = ch8.at[:, :, lo : lo + _LW, lo : lo + _LW].add(-fut_loc.astype(jnp.float32))

    maps = jnp.concatenate(
        [
            jnp.stack([ch0, ch1, ch2, ch3], axis=1).astype(jnp.float32),
            ch4[:, None],
            jnp.stack([ch5, ch6, ch7], axis=1),
            ch8,
        ],
        axis=1,
    )

    relf = rel.astype(jnp.float32)
    mag = jnp.sqrt(jnp.sum(relf * relf, axis=1))
    unit = jnp.where(mag[:, None] > 0, relf / jnp.where(mag > 0, mag, 1.0)[:, None], relf)
    vectors = jnp.concatenate([unit, jnp.minimum(mag, MAG_CLIP)[:, None]], axis=1)
    return maps, vectors


observe_from_tables_jit = jax.jit(observe_from_tables)


@jax.jit
def _observe_jit(obstacles, positions, goals, next_goals, last_positions, still, fields, next_fields):
    if fields is None:
        fields = cost2go.distance_fields(obstacles, goals)
    if next_fields is None:
        next_fields = cost2go.distance_fields(obstacles, next_goals)
    tables = corridor_tables(obstacles)
    return observe_from_tables(tables, obstacles, positions, goals, last_positions, still, fields, next_fields)


def _as_cells(name, x, n, obstacles, free_required=True):
    a = np.asarray(x)
    if a.ndim != 2 or a.shape[1] != 2 or (n is not None and a.shape[0] != n):
        want = f"({n}, 2)" if n is not None else "(N, 2)"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    a = integer_cells(name, a)
    check_cells(obstacles, a, name, free=free_required)
    return a.astype(np.int32)


def _as_fields(name, x, n, h, w):
    f = np.asarray(x)
    if f.shape != (n, h, w):
        raise ValueError(f"{name} must have shape ({n}, {h}, {w}), got {f.shape}")
    if not np.issubdtype(f.dtype, np.floating):
        raise ValueError(f"{name} must be floating point (cost2go.UNREACHABLE = +inf), got {f.dtype}")
    if np.isnan(f).any():
        raise ValueError(f"{name} contains NaN")
    if (f < 0).any():
        raise ValueError(f"{name} has negative values; unreachable cells must be +inf (cost2go.UNREACHABLE)")
    return f.astype(np.float32)


def observe(obstacles, positions, goals, next_goals, last_positions, still, fields=None, next_fields=None):
    """PRIMAL2 observations of one scene, after validating the input.

    Args:
      obstacles: (H, W) bool, True = obstacle (off-map cells count as obstacles).
      positions, goals, next_goals: (N, 2) int (row, col), on free cells; positions distinct.
      last_positions: (N, 2) int, each agent's most recent position in its 30-entry history that
        differs from its current one; its current cell where there is none.
      still: (N,) bool, True iff there is none (then ``last_positions[k] == positions[k]``).
      fields, next_fields: optional (N, H, W) float cost-to-go to ``goals`` / ``next_goals``
        (``cost2go.UNREACHABLE`` = +inf on obstacles and unreachable cells); None = unit BFS.
    Returns:
      maps (N, 11, 11, 11) float32 (PRIMAL2's channels first, (row, col) frame), vectors (N, 3)
      float32 [dx, dy, mag].
    Raises:
      ValueError naming the first problem found, before anything is computed.
    """
    obst = as_obstacles(obstacles)
    h, w = obst.shape
    pos = _as_cells("positions", positions, None, obst)
    n = pos.shape[0]
    if n == 0:
        raise ValueError("positions must hold at least one agent")
    flat = pos[:, 0].astype(np.int64) * w + pos[:, 1]
    if len(np.unique(flat)) != n:
        raise ValueError("positions must be distinct cells (agents cannot share a cell)")
    gl = _as_cells("goals", goals, n, obst)
    ng = _as_cells("next_goals", next_goals, n, obst)
    last = _as_cells("last_positions", last_positions, n, obst)
    st = np.asarray(still)
    if st.shape != (n,):
        raise ValueError(f"still must have shape ({n},), got {st.shape}")
    if st.dtype != bool:
        if not np.isin(st, (0, 1)).all():
            raise ValueError("still must be bool")
        st = st.astype(bool)
    same = np.all(last == pos, axis=1)
    bad = same != st
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(
            f"agent {k}: still={bool(st[k])} but last_positions {tuple(last[k].tolist())} "
            f"{'equals' if same[k] else 'differs from'} its position {tuple(pos[k].tolist())}; "
            "still must be True exactly when last_positions is the current cell"
        )
    f = None if fields is None else _as_fields("fields", fields, n, h, w)
    nf = None if next_fields is None else _as_fields("next_fields", next_fields, n, h, w)
    return _observe_jit(obst, pos, gl, ng, last, st, f, nf)


# ---- position history -----------------------------------------------------------------------


class History(NamedTuple):
    """The official 30-entry position history, reduced to what the observer reads (a pytree).

    Attributes:
      last: (N, 2) int32, the cell the agent occupied before its current run of stays.
      run: (N,) int32, length of the trailing run of the current cell in the history (capped).
      moved: (N,) bool, the agent has moved at least once.
    """

    last: Array
    run: Array
    moved: Array


def history_init(positions: Array) -> History:
    """History at episode start (one entry, the start cell)."""
    positions = jnp.asarray(positions, jnp.int32)
    n = positions.shape[0]
    return History(positions, jnp.ones((n,), jnp.int32), jnp.zeros((n,), bool))


def history_update(hist: History, old_positions: Array, new_positions: Array) -> History:
    """Append the new cells (one step) to the history."""
    old_positions = jnp.asarray(old_positions, jnp.int32)
    new_positions = jnp.asarray(new_positions, jnp.int32)
    moved_now = jnp.any(new_positions != old_positions, axis=1)
    last = jnp.where(moved_now[:, None], old_positions, hist.last)
    run = jnp.where(moved_now, 1, jnp.minimum(hist.run + 1, HISTORY_LEN))
    return History(last, run.astype(jnp.int32), hist.moved | moved_now)


def history_last(hist: History, positions: Array) -> tuple[Array, Array]:
    """(last_positions, still) as :func:`observe` takes them.

    The last distinct position is in the 30-entry window iff the agent has moved and its current
    run of stays fills fewer than all 30 entries.
    """
    still = ~hist.moved | (hist.run >= HISTORY_LEN)
    last = jnp.where(still[:, None], jnp.asarray(positions, jnp.int32), hist.last)
    return last, still
