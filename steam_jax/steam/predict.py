"""Prediction: shortest-path rollouts and spatio-temporal congestion points (fixed-size buffers).

Paths come from ``cost2go.shortest_path_rollout`` on the *static* fields (tie-break: lowest action id
among minimisers of ``w(u) + J(u)``, order up, down, left, right; an agent at its goal stays there).

A congestion point is ``(i, j, v_i, v_j, h)`` with ``i < j`` and ``1 <= h <= H``:

* vertex conflict: ``P_i(h) = P_j(h) = v`` (``v_i = v_j = v``), the paper's definition;
* swap conflict (``detect_swaps``): ``P_i(h-1) = P_j(h)`` and ``P_i(h) = P_j(h-1)``, ``P_i(h) != P_i(h-1)``;
  ``v_r = P_r(h)`` is the vertex agent ``r`` would enter.

Pairs are formed by a sorted-window scan (``group`` agents per shared cell; see ``congestion_points``).
``num_found`` counts *all* points, ``num_paired`` those the scan formed; ``unpaired = num_found -
num_paired`` are pairs never formed because more than ``group`` agents share a (cell, offset) or an
(edge, offset). At most ``K`` of the formed points are kept, earliest first: ordered by ``h``, then
vertex before swap conflicts, then by cell; ``overflow = num_paired - K`` when positive. So
``sum(valid) + overflow + unpaired == num_found``.
Inactive agents (finished under ``on_target='finish'``) occupy nothing and take part in no point, and
under 'finish' an agent predicted to arrive at offset h occupies nothing after h (``arrival_offsets``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax

from steam_jax import cost2go
from steam_jax.ops import first_true, stable_argsort
from steam_jax.types import Array


@struct.dataclass
class CongestionPoints:
    """Fixed-size buffer of K congestion points (rows with ``valid == False`` are padding).

    Attributes:
      agents: (K, 2) int32 ``(i, j)``, ``i < j`` (0 in padding rows).
      cells: (K, 2, 2) int32, ``cells[k, r]`` = (row, col) of the vertex agent ``agents[k, r]`` is in
        at offset h (equal for vertex conflicts).
      h: (K,) int32 offset (>= 1).
      swap: (K,) bool, edge-swap conflict (False = vertex conflict).
      valid: (K,) bool.
      num_found: () int32, number of points that exist (every pair), before pairing and truncation.
      num_paired: () int32, number of points the window scan formed (<= num_found).
    """

    agents: Array
    cells: Array
    h: Array
    swap: Array
    valid: Array
    num_found: Array
    num_paired: Array

    @property
    def overflow(self) -> Array:
        """Formed points beyond the K buffer (dropped, latest first)."""
        return jnp.maximum(self.num_paired - self.valid.shape[0], 0)

    @property
    def unpaired(self) -> Array:
        """Points never formed: more than ``group`` agents shared one (cell, h) or (edge, h)."""
        return self.num_found - self.num_paired


@jax.named_scope("steam_predict")  # the profile's parts (steam_speed.py --trace)
def predict_paths(fields: Array, obstacles: Array, positions: Array, horizon: int, moves: Array | None = None) -> Array:
    """(N, H + 1, 2) int32 predicted cells; ``out[:, 0] = positions`` (static unit weights). ``moves``:
    ``cost2go.greedy_moves(fields, obstacles)`` when the caller holds it (the same paths)."""
    return cost2go.shortest_path_rollout(fields, obstacles, positions, horizon, moves=moves)


def arrival_offsets(paths: Array, goals: Array) -> Array:
    """(N,) int32: the first offset h >= 1 at which each predicted path stands on its goal, H when it
    never does (an agent already on its goal stays there, so it arrives at h = 1).

    Under ``on_target='finish'`` POGEMA removes an agent at the end of the step it reaches its goal:
    it still holds the goal cell at that offset (another agent entering the cell then collides with
    it) and nothing after it, so it is the last offset the agent occupies."""
    at_goal = jnp.all(paths[:, 1:] == goals[:, None], axis=-1)  # (N, H)
    return jnp.where(jnp.any(at_goal, axis=1), jnp.argmax(at_goal, axis=1) + 1, paths.shape[1] - 1).astype(jnp.int32)


GROUP = 4  # default window: agents sharing a (vertex, h) that are paired by the sorted-window scan


def _sort_rows(keys: Array, ids: Array, bound: int | None):
    """Each row of ``keys`` (H, N) sorted (stable), and ``ids`` in the same order; ``bound``: static,
    keys lie in ``[0, bound)`` (None: unknown)."""
    order = stable_argsort(keys, bound)
    return jnp.take_along_axis(keys, order, axis=1), jnp.take_along_axis(ids, order, axis=1)


def _window_pairs(keys: Array, ids: Array, group: int, bound: int | None = None):
    """Pairs of equal keys within ``group - 1`` positions of each other in sorted order.

    keys, ids: (H, N); ``bound`` as in ``_sort_rows``.
    Returns (mask, a, b) each (H, N, group - 1): positions t and t + d (d >= 1).
    """
    sk, sid = _sort_rows(keys, ids, bound)
    return (*_pairs_apart(lambda d: sk[:, :-d] == sk[:, d:], sid, group), sk)


def _pairs_apart(eq_at, ids: Array, group: int):
    """(mask, a, b), each (H, N, group - 1): entries t and t + d of each row for d = 1 .. group - 1,
    paired where ``eq_at(d)`` ((H, N - d) bool) holds; ``a`` / ``b`` their ``ids`` (0 past the row)."""
    n = ids.shape[1]
    masks, a, b = [], [], []
    for d in range(1, group):
        if d < n:
            pad = lambda x, fill: jnp.pad(x, ((0, 0), (0, d)), constant_values=fill)  # noqa: E731
            masks.append(pad(eq_at(d), False))
            a.append(pad(ids[:, :-d], 0))
            b.append(pad(ids[:, d:], 0))
        else:
            masks.append(jnp.zeros(ids.shape, bool))
            a.append(jnp.zeros_like(ids))
            b.append(jnp.zeros_like(ids))
    return jnp.stack(masks, -1), jnp.stack(a, -1), jnp.stack(b, -1)


def _num_equal_pairs(sk: Array) -> Array:
    """Number of pairs with equal keys in each sorted row (all of them, not only the window)."""
    n = sk.shape[1]
    t = jnp.arange(n)
    start = jnp.where(jnp.concatenate([jnp.ones_like(sk[:, :1], bool), sk[:, 1:] != sk[:, :-1]], 1), t, 0)
    first = lax.cummax(start, axis=1)
    return jnp.sum(t - first, dtype=jnp.int32)


def _num_swap_pairs(slo: Array, shi: Array, splus: Array, sminus: Array) -> Array:
    """Number of opposite-direction pairs on each undirected edge, rows sorted by (lo, hi) (all pairs)."""
    n = slo.shape[1]
    t = jnp.arange(n)
    start = jnp.concatenate(
        [jnp.ones_like(slo[:, :1], bool), (slo[:, 1:] != slo[:, :-1]) | (shi[:, 1:] != shi[:, :-1])], 1
    )
    first = lax.cummax(jnp.where(start, t, 0), axis=1)
    p_ex = jnp.cumsum(splus, axis=1, dtype=jnp.int32) - splus  # count strictly before t
    m_ex = jnp.cumsum(sminus, axis=1, dtype=jnp.int32) - sminus
    at_first = lambda x: jnp.take_along_axis(x, first, axis=1)  # noqa: E731
    later_plus = jnp.where(splus, m_ex - at_first(m_ex), 0)  # earlier opposite agents in the group
    later_minus = jnp.where(sminus, p_ex - at_first(p_ex), 0)
    return jnp.sum(later_plus + later_minus, dtype=jnp.int32)


@jax.named_scope("steam_points")  # the profile's parts (steam_speed.py --trace)
def congestion_points(
    paths: Array,
    active: Array,
    width: int,
    max_points: int,
    detect_swaps: bool = False,
    group: int = GROUP,
    h_limit: Array | None = None,
    num_cells: int | None = None,
    until: Array | None = None,
) -> CongestionPoints:
    """All pairwise congestion points of the predicted paths, earliest ``max_points`` kept.

    Agents are sorted by cell at every offset (``argsort``, O(H N log N), no N x N table); agents that
    share a cell are paired with the next ``group - 1`` agents in that order, so every pair is formed
    unless more than ``group`` agents are predicted on one vertex at one offset (or one edge, for
    swaps). ``num_found`` counts every pair all the same, so the pairs never formed are reported as
    ``unpaired`` (``group >= N`` forms them all, at O(H N group) memory). Order within one offset:
    vertex conflicts (by cell id, then agent id), then swap conflicts (by edge).

    Args:
      paths: (N, H + 1, 2) int32 from ``predict_paths``.
      active: (N,) bool; inactive agents are ignored.
      width: static map width (cell id = row * width + col).
      max_points: static K.
      detect_swaps: static; also report edge swaps.
      group: static pairing window (>= 2).
      h_limit: optional traced int: offsets h > h_limit are ignored (they lie beyond the episode).
      num_cells: static number of map cells (H_map * W_map), if known: cell ids lie below it, which
        lets the per-offset sort run on packed keys (same order).
      until: optional (N,) int32, the last offset each agent occupies a cell (``arrival_offsets``
        under ``on_target='finish'``); after it the agent takes part in no point.
    """
    n, hp1, _ = paths.shape
    cid = paths[..., 0] * width + paths[..., 1]  # (N, H+1)
    big = jnp.iinfo(jnp.int32).max
    ids = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), (hp1 - 1, n))
    # unique per agent, so inactive agents never match; above every cell id when the map size is known
    sentinel = big - ids if num_cells is None else num_cells + ids
    live = jnp.broadcast_to(active[None, :], (hp1 - 1, n))
    if h_limit is not None:
        live = live & (jnp.arange(1, hp1)[:, None] <= h_limit)
    if until is not None:
        live = live & (jnp.arange(1, hp1)[:, None] <= until[None, :])
    cur = jnp.where(live, cid[:, 1:].T, sentinel)  # (H, N) cell at offset h = 1..H
    bound = None if num_cells is None else num_cells + n
    if not detect_swaps:
        sk, sid = _sort_rows(cur, ids, bound)
        valid, h, ai, bi, num_paired = _first_run_pairs(sk, sid, group, max_points)
        return _points(paths, valid, h, ai, bi, jnp.zeros_like(valid), _num_equal_pairs(sk), num_paired)
    m_v, a_v, b_v, sk = _window_pairs(cur, ids, group, bound)
    num_found = _num_equal_pairs(sk)
    kinds = [(m_v, a_v, b_v)]
    if detect_swaps:
        prev = cid[:, :-1].T
        nxt = cid[:, 1:].T
        moving = (prev != nxt) & live
        lo, hi = jnp.minimum(prev, nxt), jnp.maximum(prev, nxt)
        # undirected edge id; sorting lo first then hi via a combined stable argsort on each
        o1 = jnp.argsort(hi, axis=1, stable=True)
        lo1 = jnp.take_along_axis(lo, o1, 1)
        o2 = jnp.take_along_axis(o1, jnp.argsort(lo1, axis=1, stable=True), 1)  # sorted by (lo, hi)
        slo, shi = jnp.take_along_axis(lo, o2, 1), jnp.take_along_axis(hi, o2, 1)
        smov = jnp.take_along_axis(moving, o2, 1)
        sprev = jnp.take_along_axis(prev, o2, 1)
        snxt = jnp.take_along_axis(nxt, o2, 1)
        num_found = num_found + _num_swap_pairs(slo, shi, smov & (sprev == slo), smov & (sprev == shi))
        def opposite(d):  # the same undirected edge, crossed in opposite directions (same direction = vertex)
            eq = (slo[:, :-d] == slo[:, d:]) & (shi[:, :-d] == shi[:, d:]) & smov[:, :-d] & smov[:, d:]
            return eq & (sprev[:, :-d] == snxt[:, d:])

        m_s, a, b = _pairs_apart(opposite, o2, group)
        kinds.append((m_s, a.astype(jnp.int32), b.astype(jnp.int32)))
    mask = jnp.stack([k[0] for k in kinds], axis=1)  # (H, kinds, N, G-1): flat order = earliest first
    a_all = jnp.stack([k[1] for k in kinds], axis=1).reshape(-1)
    b_all = jnp.stack([k[2] for k in kinds], axis=1).reshape(-1)
    flat = mask.reshape(-1)
    per_h = len(kinds) * n * (group - 1)
    idx = first_true(flat, max_points)
    num_paired = jnp.sum(flat, dtype=jnp.int32)
    valid = jnp.arange(max_points) < num_paired
    h = (idx // per_h + 1).astype(jnp.int32)
    kind = (idx % per_h) // (n * (group - 1))
    return _points(paths, valid, h, a_all[idx], b_all[idx], kind == 1, num_found, num_paired)


def _points(paths, valid, h, ai, bi, swap, num_found, num_paired) -> CongestionPoints:
    """The buffer of the K chosen pairs ``(ai, bi)`` at offsets ``h``, padding rows zeroed."""
    agents = jnp.stack([jnp.minimum(ai, bi), jnp.maximum(ai, bi)], axis=-1).astype(jnp.int32)
    cells = paths[agents, h[:, None]]  # (K, 2, 2): each agent's own cell at offset h
    zero = jnp.zeros_like
    return CongestionPoints(
        agents=jnp.where(valid[:, None], agents, zero(agents)),
        cells=jnp.where(valid[:, None, None], cells, zero(cells)),
        h=jnp.where(valid, h, 1),
        swap=valid & swap,
        valid=valid,
        num_found=num_found,
        num_paired=num_paired,
    )


def _first_run_pairs(sk: Array, sid: Array, group: int, size: int):
    """The first ``size`` pairs of the window scan over rows ``sk`` (H, N) sorted per row (``sid``:
    the agent at each sorted position), in the scan's order (offset, position t, distance d),
    without its (H, N, group - 1) mask: equal keys are contiguous, so t pairs with t + 1 .. t +
    min(end(t) - t - 1, group - 1), end(t) the end of its run. Pair k is found by a binary search
    in the running count of pairs per position. Returns (valid, h, a, b) each (size,) and the
    number of pairs formed."""
    hh, n = sk.shape
    t = jnp.arange(n, dtype=jnp.int32)
    heads = jnp.where(sk[:, 1:] != sk[:, :-1], t[1:], n)  # (H, N - 1): the run starting at t + 1
    end = jnp.concatenate([lax.cummin(heads, axis=1, reverse=True), jnp.full((hh, 1), n, jnp.int32)], 1)
    count = jnp.minimum(end - t - 1, group - 1).reshape(-1)  # pairs opened at each (h, t)
    upto = jnp.cumsum(count, dtype=jnp.int32)
    k = jnp.arange(size, dtype=jnp.int32)
    p = jnp.minimum(jnp.searchsorted(upto, k, side="right"), hh * n - 1).astype(jnp.int32)
    d = k - (upto[p] - count[p]) + 1
    row, col = p // n, p % n
    return k < upto[-1], row + 1, sid[row, col], sid[row, jnp.minimum(col + d, n - 1)], upto[-1]
