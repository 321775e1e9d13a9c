"""PRIMAL2's static corridor analysis (``Env_Builder.World.get_corridors``) as jittable JAX.

Ports ``Env_Builder.World.get_corridors`` of PRIMAL2 (Damani et al. 2021, github.com/marmotlab/PRIMAL2);
decisions in docs/primal2.md "Observation".

A cell's *degree* is its number of free 4-neighbours; cells off the map count as obstacles, so a
map padded bottom/right with obstacles and a POGEMA map without an obstacle border give the same
tables as the official bordered map. Free cells of degree 1 or 2 are *corridor candidates*; free
cells of degree >= 3 are *junctions*. A 4-connected component of candidates is a path or a ring.
The official code scans row-major and seeds a corridor at the first degree-2 cell of a component
that has a candidate neighbour; a DFS from the seed walks the component; junctions next to it are
its EndPoints, in DFS order (the seed's first free neighbour in the order right, down, up, left is
walked first). The Positions list is then reordered from EndPoints[0] to EndPoints[1].

Here the same result is computed with static shapes, no Python loop over cells:

1. component labels by min-label propagation (``lax.while_loop``); the label is the flat index of
   the component's seed (the smallest seedable flat index), so it is also the official scan order;
2. distances from the seed along each side (``lax.while_loop``) give the DFS preorder index;
3. per-corridor quantities (side lengths, end cells, endpoints) by scatter over labels;
4. the official reorder is a piecewise-affine map of the preorder index (including its quirk on a
   loop through a single junction, reproduced: see ``docs/primal2.md``).

Edge cases the official code does not survive, and what happens here:

* a component with no endpoint (a ring, or an isolated segment with two tips): the official code
  raises IndexError; here it is *not a corridor* (``label == -1``): with no entry cell it could
  never write a blocking value, so the observation is the same as if it had one and no entries;
* a corridor whose two endpoints are 4-adjacent: the official code raises ValueError when, looking
  for the corridor cell next to an endpoint, it meets the other endpoint first (that endpoint
  carries the corridor id). Here only interior cells are accepted in that search, which gives the
  entry-to-entry path order the official code produces whenever it does not raise.

:func:`corridor_tables` is pure and jittable (vmap it over maps); :func:`corridor_tables_reference`
is a slow host-side literal DFS with the same decisions, kept for tests.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from steam_jax.types import Array

#: ``blank_env_valid_neighbor``'s neighbour order: right, down, up, left (row, col deltas).
MOVE_ORDER = ((0, 1), (1, 0), (-1, 0), (0, -1))

#: ``CorridorTables.kind`` values, as the official ``corridor_map[cell][1]``.
KIND_OBSTACLE, KIND_FREE, KIND_INTERIOR, KIND_ENDPOINT = -1, 0, 1, 2


class CorridorTables(NamedTuple):
    """Corridor tables of one (H, W) map, every field (H, W) (``delta``: (H, W, 2)); a pytree.

    Flat indices are ``row * W + col``; -1 means none.

    Attributes:
      label: int32, corridor id of an interior corridor cell (the flat index of its seed), else -1.
      kind: int32, -1 obstacle, 0 free, 1 interior corridor cell, 2 corridor endpoint.
      order: int32, index of the cell in its corridor's reordered ``Positions`` (0 next to
        EndPoints[0]), -1 outside corridors. Dead ends: 0 at the entry cell, increasing to the tip.
      length: int32, number of cells of the cell's corridor (0 outside).
      n_endpoints: int32, 1 (dead end) or 2 for corridor cells, 0 outside.
      nxt, prv: int32, flat index of ``Positions[order + 1]`` / ``Positions[order - 1]``, -1 at the
        ends and outside.
      stop_side: int32, 0 on StoppingPoints[0], 1 on StoppingPoints[1] (two-endpoint corridors
        only), else -1.
      far: int32, on a stopping cell of a two-endpoint corridor the flat index of the far endpoint
        (EndPoints[1] for side 0, EndPoints[0] for side 1); else -1.
      delta: int32 (H, W, 2), on those stopping cells (near endpoint - far endpoint) as
        (d_row, d_col) = (DeltaX, DeltaY) of the near endpoint; else 0.
    """

    label: Array
    kind: Array
    order: Array
    length: Array
    n_endpoints: Array
    nxt: Array
    prv: Array
    stop_side: Array
    far: Array
    delta: Array


def _shift(x: Array, d_row: int, d_col: int, fill) -> Array:
    """out[r, c] = x[r + d_row, c + d_col]; ``fill`` off the grid."""
    h, w = x.shape
    xp = jnp.pad(x, ((1, 1), (1, 1)), constant_values=fill)
    return xp[1 + d_row : 1 + d_row + h, 1 + d_col : 1 + d_col + w]


def corridor_tables(obstacles: Array) -> CorridorTables:
    """Corridor tables of one map (pure JAX, static shapes; jit/vmap freely).

    Args:
      obstacles: (H, W) bool, True = obstacle. Off-map cells count as obstacles.
    Returns:
      :class:`CorridorTables`.
    """
    obstacles = jnp.asarray(obstacles, bool)
    h, w = obstacles.shape
    hw = h * w
    big = jnp.int32(hw)  # "no label"; also the out-of-bounds index that scatters drop
    inf = jnp.int32(np.iinfo(np.int32).max // 2)
    free = ~obstacles
    flat = jnp.arange(hw, dtype=jnp.int32).reshape(h, w)

    nb_free = jnp.stack([_shift(free, dr, dc, False) for dr, dc in MOVE_ORDER]) & free[None]
    deg = jnp.sum(nb_free, axis=0)
    cand = free & (deg >= 1) & (deg <= 2)
    junc = free & (deg >= 3)
    nb_cand = jnp.stack([_shift(cand, dr, dc, False) for dr, dc in MOVE_ORDER])
    # check_for_singular_state: a degree-2 cell seeds only if a neighbour has degree 1 or 2.
    seedable = free & (deg == 2) & jnp.any(nb_cand, axis=0)

    # 1. Component labels = smallest seedable flat index (the official row-major seed).
    lab0 = jnp.where(seedable, flat, big)

    def lab_body(carry):
        lab, _ = carry
        m = lab
        for dr, dc in MOVE_ORDER:
            m = jnp.minimum(m, _shift(lab, dr, dc, big))
        new = jnp.where(cand, m, big)
        return new, jnp.any(new != lab)

    lab, _ = lax.while_loop(lambda c: c[1], lab_body, (lab0, jnp.bool_(True)))
    in_comp = cand & (lab < big)
    seed = in_comp & (lab == flat)

    # 2. The seed's first and second free neighbour (DFS order); distance from the seed per side.
    first_dir = jnp.argmax(nb_free, axis=0)  # first True in MOVE_ORDER
    later = nb_free & (jnp.arange(4)[:, None, None] > first_dir[None])
    second_dir = jnp.argmax(later, axis=0)
    start_a = jnp.zeros((h, w), bool)
    start_b = jnp.zeros((h, w), bool)
    for d, (dr, dc) in enumerate(MOVE_ORDER):
        start_a = start_a | _shift(seed & (first_dir == d), -dr, -dc, False)
        start_b = start_b | _shift(seed & (second_dir == d), -dr, -dc, False)
    walk = in_comp & ~seed  # the walks never pass through the seed
    da0 = jnp.where(start_a & walk, 1, inf)
    db0 = jnp.where(start_b & walk & ~start_a, 1, inf)

    def dist_body(carry):
        da, db, _ = carry
        ma, mb = da, db
        for dr, dc in MOVE_ORDER:
            ma = jnp.minimum(ma, _shift(da, dr, dc, inf) + 1)
            mb = jnp.minimum(mb, _shift(db, dr, dc, inf) + 1)
        na = jnp.where(walk, ma, inf)
        nb = jnp.where(walk, mb, inf)
        return na, nb, jnp.any(na != da) | jnp.any(nb != db)

    da, db, _ = lax.while_loop(lambda c: c[2], dist_body, (da0, db0, jnp.bool_(True)))
    side_a = walk & (da < inf)
    side_b = walk & (db < inf) & ~side_a  # only a ring reaches a cell from both sides

    # 3. Per-corridor quantities, indexed by label (= seed flat index); scatters drop label `big`.
    labf = jnp.where(in_comp, lab, big).ravel()
    k = jnp.zeros(hw, jnp.int32).at[labf].max(jnp.where(side_a, da, 0).ravel(), mode="drop")
    m = jnp.zeros(hw, jnp.int32).at[labf].max(jnp.where(side_b, db, 0).ravel(), mode="drop")
    labc = jnp.clip(lab, 0, hw - 1)
    k_c, m_c = k[labc], m[labc]
    is_a_end = side_a & (da == k_c)
    is_b_end = side_b & (db == m_c)
    a_end = jnp.full(hw, -1, jnp.int32).at[labf].max(jnp.where(is_a_end, flat, -1).ravel(), mode="drop")
    b_end = jnp.full(hw, -1, jnp.int32).at[labf].max(jnp.where(is_b_end, flat, -1).ravel(), mode="drop")
    b_first = jnp.full(hw, -1, jnp.int32).at[labf].max(
        jnp.where(side_b & (db == 1), flat, -1).ravel(), mode="drop"
    )
    ids = jnp.arange(hw, dtype=jnp.int32)
    a_end = jnp.where(k == 0, ids, a_end)  # an empty side ends at the seed itself
    b_end = jnp.where(m == 0, ids, b_end)

    # The junction next to a cell (first in MOVE_ORDER); a path end has at most one.
    jn = jnp.full((h, w), -1, jnp.int32)
    for dr, dc in reversed(MOVE_ORDER):
        jn = jnp.where(_shift(junc, dr, dc, False), flat + dr * w + dc, jn)
    jn = jn.ravel()
    is_lab = seed.ravel()  # per-label arrays are meaningful only at labels
    e_a = jnp.where(is_lab & (a_end >= 0), jn[jnp.clip(a_end, 0)], -1)
    e_b = jnp.where(is_lab & (b_end >= 0), jn[jnp.clip(b_end, 0)], -1)
    n_ep = (e_a >= 0).astype(jnp.int32) + (e_b >= 0).astype(jnp.int32)
    e0 = jnp.where(e_a >= 0, e_a, e_b)
    e1 = jnp.where((e_a >= 0) & (e_b >= 0), e_b, -1)

    # Reorder. Preorder index: seed 0, side a 1..k, side b k+1..k+m. Two distinct endpoints (and
    # the crash case, see module doc): the path from EndPoints[0] = k - old on side a and seed.
    # One junction at both ends (EndPoints[0] == EndPoints[1]): the official search for the cell
    # next to the endpoint finds side a's end first only if it comes first in MOVE_ORDER around
    # the junction; otherwise (or when side b is empty) the preorder is kept unchanged.
    def dir_index(src, dst):
        d = dst - src
        return jnp.select([d == 1, d == w, d == -w], [0, 1, 2], 3)

    a_first = dir_index(e0, a_end) < dir_index(e0, b_end)
    two = n_ep == 2
    geo = two & ((e0 != e1) | ((m > 0) & a_first))
    dead_b = (n_ep == 1) & (e_a < 0)  # dead end entered from side b: count from b's end
    length = 1 + k + m
    old = jnp.where(seed, 0, jnp.where(side_a, da, jnp.where(side_b, k_c + db, -1)))
    geo_c, dead_b_c, len_c = geo[labc], dead_b[labc], length[labc]
    two_c, n_ep_c = two[labc], n_ep[labc]
    new_geo = jnp.where(old <= k_c, k_c - old, old)
    order = jnp.where(geo_c | (n_ep_c == 1), new_geo, old)
    order = jnp.where(dead_b_c, len_c - 1 - new_geo, order)

    valid = in_comp & (n_ep_c >= 1)
    order = jnp.where(valid, order, -1)
    label = jnp.where(valid, lab, -1)

    # Successor / predecessor in Positions order: a path neighbour, except the one jump of a kept
    # preorder on a loop with both sides non-empty (side a's end -> side b's first cell).
    nxt = jnp.full((h, w), -1, jnp.int32)
    prv = jnp.full((h, w), -1, jnp.int32)
    for dr, dc in MOVE_ORDER:
        o_n = _shift(order, dr, dc, -1)
        l_n = _shift(label, dr, dc, -1)
        same = valid & (l_n == label)
        nxt = jnp.where(same & (o_n == order + 1), flat + dr * w + dc, nxt)
        prv = jnp.where(same & (o_n == order - 1), flat + dr * w + dc, prv)
    jump = two & ~geo & (k > 0) & (m > 0)
    jump_c = valid & jump[labc]
    nxt = jnp.where(jump_c & (flat == a_end[labc]), b_first[labc], nxt)
    prv = jnp.where(jump_c & (flat == b_first[labc]), a_end[labc], prv)

    stop0 = valid & (order == 0)
    stop1 = valid & two_c & (order == len_c - 1) & ~stop0
    stop_side = jnp.where(stop0 & (n_ep_c >= 1), 0, jnp.where(stop1, 1, -1))
    e0_c, e1_c = e0[labc], e1[labc]
    far = jnp.where(stop0 & two_c, e1_c, jnp.where(stop1, e0_c, -1))
    e0r, e0c = e0_c // w, e0_c % w
    e1r, e1c = e1_c // w, e1_c % w
    sign = jnp.where(stop0, 1, -1)
    on_two_stop = (stop0 & two_c) | stop1
    delta = jnp.stack([sign * (e0r - e1r), sign * (e0c - e1c)], axis=-1)
    delta = jnp.where(on_two_stop[..., None], delta, 0).astype(jnp.int32)

    ep_mask = jnp.zeros(hw, bool)
    ep_mask = ep_mask.at[jnp.where(e_a >= 0, e_a, hw)].set(True, mode="drop")
    ep_mask = ep_mask.at[jnp.where(e_b >= 0, e_b, hw)].set(True, mode="drop")
    kind = jnp.where(ep_mask.reshape(h, w), KIND_ENDPOINT, KIND_FREE)
    kind = jnp.where(obstacles, KIND_OBSTACLE, jnp.where(valid, KIND_INTERIOR, kind))

    return CorridorTables(
        label=label.astype(jnp.int32),
        kind=kind.astype(jnp.int32),
        order=order.astype(jnp.int32),
        length=jnp.where(valid, len_c, 0).astype(jnp.int32),
        n_endpoints=jnp.where(valid, n_ep_c, 0).astype(jnp.int32),
        nxt=jnp.where(valid, nxt, -1).astype(jnp.int32),
        prv=jnp.where(valid, prv, -1).astype(jnp.int32),
        stop_side=stop_side.astype(jnp.int32),
        far=far.astype(jnp.int32),
        delta=delta,
    )


corridor_tables_jit = jax.jit(corridor_tables)


# ----------------------------------------------------------------------------------------------
# Host-side literal version (tests only): the official scan + recursive DFS + reorder, written as
# an explicit DFS, with the two documented decisions.


def corridor_tables_reference(obstacles) -> CorridorTables:
    """Slow numpy version of :func:`corridor_tables` (a direct DFS, same decisions); for tests."""
    obst = np.asarray(obstacles, bool)
    h, w = obst.shape

    def nbrs(r, c):
        if obst[r, c]:
            return [None] * 4
        out = []
        for dr, dc in MOVE_ORDER:
            rr, cc = r + dr, c + dc
            out.append((rr, cc) if 0 <= rr < h and 0 <= cc < w and not obst[rr, cc] else None)
        return out

    def deg(r, c):
        return sum(p is not None for p in nbrs(r, c))

    cmap = {(r, c): [-1, -1 if obst[r, c] else 0] for r in range(h) for c in range(w)}
    visited = set()
    corridors = {}
    for r in range(h):
        for c in range(w):
            nb = nbrs(r, c)
            if obst[r, c] or deg(r, c) != 2 or (r, c) in visited:
                continue
            if not any(p is not None and deg(*p) in (1, 2) for p in nb):
                continue
            cid = r * w + c
            cor = {"Positions": [(r, c)], "EndPoints": []}
            corridors[cid] = cor
            cmap[(r, c)] = [cid, 1]
            visited.add((r, c))
            # DFS in the official recursion order, with an explicit stack of pending neighbours.
            for p in nb:
                if p is None:
                    continue
                stack = [p]
                while stack:
                    cell = stack.pop()
                    d = deg(*cell)
                    if d >= 3:
                        cor["EndPoints"].append(cell)
                        cmap[cell] = [cid, 2]
                        continue
                    if cell in visited:  # only the seed's second call can revisit (rings)
                        continue
                    visited.add(cell)
                    cor["Positions"].append(cell)
                    cmap[cell] = [cid, 1]
                    pend = [q for q in nbrs(*cell) if q is not None and q not in visited]
                    stack.extend(reversed(pend))
    label = np.full((h, w), -1, np.int32)
    order = np.full((h, w), -1, np.int32)
    length = np.zeros((h, w), np.int32)
    n_ep = np.zeros((h, w), np.int32)
    nxt = np.full((h, w), -1, np.int32)
    prv = np.full((h, w), -1, np.int32)
    stop_side = np.full((h, w), -1, np.int32)
    far = np.full((h, w), -1, np.int32)
    delta = np.zeros((h, w, 2), np.int32)
    kind = np.where(obst, KIND_OBSTACLE, KIND_FREE).astype(np.int32)

    def cell_next_to(ep, cid, pos):
        # Decision: only interior cells of the corridor are accepted (the official code also
        # accepts an adjacent endpoint with the corridor's id and then raises ValueError).
        for q in nbrs(*ep):
            if q is not None and cmap[q] == [cid, 1]:
                return q
        raise AssertionError("endpoint without an adjacent corridor cell")

    for cid, cor in corridors.items():
        eps = cor["EndPoints"]
        if not eps:  # ring / isolated segment: not a corridor (decision)
            continue
        pos = list(cor["Positions"])
        if len(eps) == 2:
            idx = pos.index(cell_next_to(eps[0], cid, pos))
            if idx != len(pos) - 1:
                pos = pos[: idx + 1][::-1] + pos[idx + 1 :]
            else:
                idx2 = pos.index(cell_next_to(eps[1], cid, pos))
                pos = (pos[: idx2 + 1][::-1] + pos[idx2 + 1 :])[::-1]
        else:  # dead end: from the entry cell to the tip (the observer does not use the order)
            entry = cell_next_to(eps[0], cid, pos)
            dist = {entry: 0}
            frontier = [entry]
            while frontier:
                nf = []
                for cell in frontier:
                    for q in nbrs(*cell):
                        if q is not None and cmap[q] == [cid, 1] and q not in dist:
                            dist[q] = dist[cell] + 1
                            nf.append(q)
                frontier = nf
            pos = sorted(pos, key=lambda q: dist[q])
        L = len(pos)
        for i, (r, c) in enumerate(pos):
            label[r, c], order[r, c], length[r, c], n_ep[r, c] = cid, i, L, len(eps)
            kind[r, c] = KIND_INTERIOR
            if i + 1 < L:
                nxt[r, c] = pos[i + 1][0] * w + pos[i + 1][1]
            if i > 0:
                prv[r, c] = pos[i - 1][0] * w + pos[i - 1][1]
        for ep in eps:
            kind[ep] = KIND_ENDPOINT
        r0, c0 = pos[0]
        stop_side[r0, c0] = 0
        if len(eps) == 2:
            (a_r, a_c), (b_r, b_c) = eps
            far[r0, c0] = b_r * w + b_c
            delta[r0, c0] = (a_r - b_r, a_c - b_c)
            r1, c1 = pos[-1]
            if (r1, c1) != (r0, c0):
                stop_side[r1, c1] = 1
                far[r1, c1] = a_r * w + a_c
                delta[r1, c1] = (b_r - a_r, b_c - a_c)
    return CorridorTables(label, kind, order, length, n_ep, nxt, prv, stop_side, far, delta)
