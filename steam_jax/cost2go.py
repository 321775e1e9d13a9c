"""Cost-to-go fields on dense grids, as pure jittable JAX.

* ``distance_fields``: unit-cost 4-connected BFS from each goal, as a wavefront in ``lax.while_loop``
  (one dilation of the frontier per layer; iterations = BFS depth + 1). The frontier, the
  visited set and the distances live bit-packed (32 columns per uint32 word; distances as bit
  planes), so a layer touches ~1/8 of the bytes a bool/float32 wavefront does: the batched BFS is
  memory-bound (the whole batch's wavefront is streamed once per layer), see ``bfs_fields``.
* ``weighted_distance_fields``: Bellman relaxation for per-agent vertex weights ``w(u)`` = cost of
  *entering* cell ``u``: ``J(g) = 0``, ``J(v) = min_u w(u) + J(u)`` over the 4 neighbours ``u`` of ``v``.
  With ``w == 1`` it equals ``distance_fields``. It starts from the unit BFS through the cells of
  weight 1 (an upper bound, exact where the best path pays no other weight), so iterations = the
  largest hop count from a cell to the last weighted cell of its best path.
* ``shortest_path_rollout``: the deterministic path an agent follows downhill on its field.

Sentinel: obstacle cells and cells that cannot reach the goal hold ``UNREACHABLE = +inf`` (float32).
A goal that lies on an obstacle gives an all-``inf`` field.

All functions take one grid; vmap them for batches of episodes. Shapes: obstacles (H, W) bool,
goals (N, 2) int32 (row, col), fields (N, H, W) float32.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

from steam_jax.ops import stable_argsort
from steam_jax.types import MOVES, MOVES_NP, Array

UNREACHABLE = jnp.inf
# Action order used for tie-breaking: up, down, left, right (POGEMA action ids 1..4).
_NEIGHBOUR_ACTIONS = (1, 2, 3, 4)


def _shift(x: Array, d_row: int, d_col: int, fill) -> Array:
    """out[..., r, c] = x[..., r + d_row, c + d_col] (``fill`` outside the grid)."""
    h, w = x.shape[-2:]
    pad = [(0, 0)] * (x.ndim - 2) + [(1, 1), (1, 1)]
    xp = jnp.pad(x, pad, constant_values=fill)
    return xp[..., 1 + d_row : 1 + d_row + h, 1 + d_col : 1 + d_col + w]


def _min4(x: Array) -> Array:
    inf = jnp.array(jnp.inf, x.dtype)
    return jnp.minimum(
        jnp.minimum(_shift(x, -1, 0, inf), _shift(x, 1, 0, inf)),
        jnp.minimum(_shift(x, 0, -1, inf), _shift(x, 0, 1, inf)),
    )


def _goal_onehot(shape, goals: Array, free: Array) -> Array:
    h, w = shape
    n = goals.shape[0]
    oh = jnp.zeros((n, h, w), bool).at[jnp.arange(n), goals[:, 0], goals[:, 1]].set(True)
    return oh & free[None]


def pack_cols(x: Array) -> Array:
    """(..., H, W) bool (or 0 / 1 integers) -> (..., H, ceil(W/32)) uint32; bit j of word q is column
    32q + j (pad bits 0)."""
    w = x.shape[-1]
    wp = -(-w // 32)
    x = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, 32 * wp - w)]).reshape(x.shape[:-1] + (wp, 32))
    # the bits are disjoint, so the sum is their OR
    return jnp.sum(x.astype(jnp.uint32) << jnp.arange(32, dtype=jnp.uint32), axis=-1, dtype=jnp.uint32)


def unpack_cols(p: Array, w: int) -> Array:
    """Inverse of ``pack_cols``: (..., H, Wp) uint32 -> (..., H, W) uint32 of 0 / 1."""
    bits = (p[..., None] >> jnp.arange(32, dtype=jnp.uint32)) & jnp.uint32(1)
    return bits.reshape(p.shape[:-1] + (32 * p.shape[-1],))[..., :w]


def packed_onehot(b: int, h: int, nw: int, cells: Array) -> Array:
    """(B, H, NW) uint32 with the one bit of ``cells[i]`` (row, col) set in map i."""
    words = jnp.zeros((b, h, nw), jnp.uint32)
    bit = jnp.uint32(1) << (cells[:, 1] % 32).astype(jnp.uint32)
    return words.at[jnp.arange(b), cells[:, 0], cells[:, 1] // 32].set(bit)


def dilate4_packed(f: Array) -> Array:
    """4-neighbour dilation of a packed (..., H, Wp) frontier (cells off the grid are never set by
    rows; column bits past W can be, and are cleared by the caller's ``& free``)."""
    z = jnp.zeros_like(f[..., :1, :])
    vert = jnp.concatenate([f[..., 1:, :], z], -2) | jnp.concatenate([z, f[..., :-1, :]], -2)
    zw = jnp.zeros_like(f[..., :1])
    prev = jnp.concatenate([zw, f[..., :-1]], -1)  # word q-1 (its bit 31 is column 32q - 1)
    nxt = jnp.concatenate([f[..., 1:], zw], -1)  # word q+1 (its bit 0 is column 32q + 32)
    left_nbr = (f << 1) | (prev >> 31)  # cell c gets a set cell c - 1
    right_nbr = (f >> 1) | (nxt << 31)  # cell c gets a set cell c + 1
    return vert | left_nbr | right_nbr


def _fold_batch(x: Array, batched: bool, axis_size: int) -> Array:
    """A pooled batching rule's items: (B, M, ...) -> (B * M, ...), an unbatched (M, ...) broadcast first."""
    x = x if batched else jnp.broadcast_to(x, (axis_size,) + x.shape)
    return x.reshape((-1,) + x.shape[2:])


def staged_while(step, items, alive: Array, shared=(), shrink: int = 4, stages: int = 2):
    """``while any(alive): items, alive, shared = step(items, alive, shared)``, with the finished items
    dropped from the work as they finish.

    Args:
      step: one iteration on M' items (any M' <= M): ``(items, alive, shared) -> same``. It must leave
        a dead item unchanged and keep it dead (frontier exhausted, field converged, ...), treat the
        items independently, and read nothing but its arguments (no closed-over arrays).
      items: pytree of arrays with a leading item axis M (per-item operands included).
      alive: (M,) bool.
      shared: pytree carried by every stage that evolves the same whichever items are alive (e.g. a
        layer counter common to all items).
      shrink, stages: static; stage s < stages works on a buffer of ``M / shrink**s`` items, gathered
        (alive first) once no more than that many are alive; the last stage runs until none is. Every
        item sees exactly the iterations of the plain loop, so results are bit-identical to it; the
        cost follows the live items instead of the slowest one. Each stage is one more loop to
        compile, so few stages with a large shrink.
    Returns:
      (items, alive, shared) after the loop (``alive`` all False).

    Under ``vmap`` the loops of all episodes are pooled into one (a custom batching rule folds the
    batch axis into the item axis, with one more stage per factor ``shrink`` of episodes): an
    episode's items stop costing when they finish, not when the batch's slowest episode does. The
    returned ``shared`` is then the pooled loop's.
    """

    @jax.custom_batching.custom_vmap
    def run(items, alive, shared):
        return _staged_while(step, items, alive, shared, shrink, stages)

    @run.def_vmap
    def pooled(axis_size, in_batched, items, alive, shared):
        items_b, alive_b, shared_b = in_batched
        if any(jax.tree.leaves(shared_b)):  # a per-episode shared carry cannot be pooled
            axes = jax.tree.map(lambda b: 0 if b else None, (items_b, alive_b, shared_b))
            out = jax.vmap(lambda i, a, s: _staged_while(step, i, a, s, shrink, stages), in_axes=axes)(items, alive, shared)
            return out, jax.tree.map(lambda _: True, out)

        fold = lambda x, b: _fold_batch(x, b, axis_size)  # noqa: E731
        extra = max(0, round(math.log(axis_size, shrink))) if shrink > 1 and axis_size > 1 else 0
        flat, flat_alive, shared = staged_while(step, jax.tree.map(fold, items, items_b), fold(alive, alive_b),
                                                shared, shrink, stages + extra)
        unfold = lambda x: x.reshape((axis_size, -1) + x.shape[1:])  # noqa: E731
        out = (jax.tree.map(unfold, flat), unfold(flat_alive), shared)
        return out, (jax.tree.map(lambda _: True, out[0]), True, jax.tree.map(lambda _: False, shared))

    return run(items, alive, shared)


def live_map(fn, shared, tables, rows: Array, alive: Array, out, dest: Array, blocks: int = 8):
    """``fn`` on the live items only, each result written straight into row ``dest[i]`` of ``out``;
    the items are gathered from row tables a block of ``M / blocks`` live items at a time.

    Args:
      fn: ``(shared_rows, table_rows, live) -> results`` on M' items (any M'): ``shared_rows`` holds
        each item's copy of ``shared``, ``table_rows`` its row ``rows[i]`` of every table, and the
        results (a pytree shaped like ``out``'s rows) have a leading item axis. It must treat the
        items independently and read nothing but its arguments. A block's padding comes with
        ``live`` False (its results are dropped).
      shared: pytree of arrays common to all items (e.g. the map).
      tables: pytree of arrays with a leading row axis R. rows: (M,) int32 row of each item.
      alive: (M,) bool.
      out: pytree of arrays with a leading row axis R_out; dest: (M,) int32 row of ``out`` that a
        live item's results replace (distinct among the live items). The other rows keep ``out``.
      blocks: static; a block holds ``ceil(M / blocks)`` items, and as many blocks run as the live
        items need, so the work follows the live items to within a block.
    Returns:
      ``out`` with the live items' rows replaced.

    Under ``vmap`` the items of all episodes are pooled (the batch axis folded into the item axis, as
    in ``staged_while``; each item keeps its episode's ``shared``, table rows and ``out`` rows), so the
    blocks hold the live items of the whole batch, and nothing of the size of every item's inputs
    or results is built.
    """
    ep = jnp.zeros(alive.shape, jnp.int32)
    shared = jax.tree.map(lambda x: x[None], shared)
    return _live_map_pooled(fn, blocks, shared, ep, tables, rows, alive, out, dest)


def _live_map_pooled(fn, blocks, shared, ep, tables, rows, alive, out, dest):
    """``live_map`` with ``shared`` given per episode (leading axis S) and each item's episode ``ep``."""

    @jax.custom_batching.custom_vmap
    def run(shared, ep, tables, rows, alive, out, dest):
        return _live_map(fn, shared, ep, tables, rows, alive, out, dest, blocks)

    @run.def_vmap
    def pooled(b, in_batched, shared, ep, tables, rows, alive, out, dest):
        sh_b, _, tb_b, _, alive_b, out_b, _ = in_batched
        fold = lambda x, bat: _fold_batch(x, bat, b)  # noqa: E731

        def offset(ix, tree, tree_b):  # per-episode row indices -> rows of the folded tree (broadcasts ix)
            (lead,) = {x.shape[1] if bat else x.shape[0] for x, bat in zip(jax.tree.leaves(tree), jax.tree.leaves(tree_b))} or {1}
            return (ix + lead * jnp.arange(b, dtype=ix.dtype)[:, None]).reshape(-1)

        res = _live_map_pooled(
            fn, blocks,
            jax.tree.map(fold, shared, sh_b), offset(ep, shared, sh_b),
            jax.tree.map(fold, tables, tb_b), offset(rows, tables, tb_b),
            fold(alive, alive_b),
            jax.tree.map(fold, out, out_b), offset(dest, out, out_b),
        )
        res = jax.tree.map(lambda x: x.reshape((b, -1) + x.shape[1:]), res)
        return res, jax.tree.map(lambda _: True, res)

    return run(shared, ep, tables, rows, alive, out, dest)


def _live_map(fn, shared, ep, tables, rows, alive, out, dest, blocks: int):
    m = alive.shape[0]
    size = -(-m // max(1, int(blocks)))
    order = stable_argsort((~alive).astype(jnp.int32), 2)  # the live items first
    order = jnp.concatenate([order, jnp.full((-(-m // size) * size - m,), order[-1])])
    count = jnp.sum(alive, dtype=jnp.int32)
    n_out = jax.tree.leaves(out)[0].shape[0]

    def body(c):
        j, out = c
        pos = j * size + jnp.arange(size, dtype=jnp.int32)
        sel = lax.dynamic_slice(order, (j * size,), (size,))
        live = pos < count
        res = fn(jax.tree.map(lambda x: x[ep[sel]], shared), jax.tree.map(lambda x: x[rows[sel]], tables), live)
        to = jnp.where(live, dest[sel], n_out)  # padding and dead items: dropped
        return j + 1, jax.tree.map(lambda o, r: o.at[to].set(r, mode="drop"), out, res)

    return lax.while_loop(lambda c: c[0] * size < count, body, (jnp.int32(0), out))[1]


def _staged_while(step, items, alive: Array, shared, shrink: int, stages: int):
    m = alive.shape[0]
    sizes = [m]
    while len(sizes) < stages and sizes[-1] > 1:
        sizes.append(max(1, sizes[-1] // shrink))
    sizes.append(0)

    def run(items, alive, shared, stop_at):
        return lax.while_loop(lambda c: jnp.sum(c[1], dtype=jnp.int32) > stop_at, lambda c: step(*c), (items, alive, shared))

    items, alive, shared = run(items, alive, shared, sizes[1])
    for size, nxt in zip(sizes[1:-1], sizes[2:]):
        idx = stable_argsort((~alive).astype(jnp.int32), 2)[:size]  # the live items first
        sub, sub_alive, shared = run(jax.tree.map(lambda x: x[idx], items), alive[idx], shared, nxt)
        items = jax.tree.map(lambda x, y: x.at[idx].set(y), items, sub)
        alive = alive.at[idx].set(sub_alive)
    return items, alive, shared


def _bfs_planes(free: Array, front: Array, nbits: int, max_depth: int | None):
    """The packed wavefront: (visited (N, H, Wp), distance bit planes (B, N, H, Wp)) from ``front``.

    free: (1 or N, H, Wp) uint32 (one mask for all sources, or one per source); front: (N, H, Wp).
    """
    planes = jnp.zeros((nbits,) + front.shape, jnp.uint32)  # distance 0 at the sources: no bits set
    bit = jnp.arange(nbits, dtype=jnp.uint32).reshape((nbits, 1, 1, 1))

    def layer(k, front, visited, planes):
        nf = dilate4_packed(front) & free & ~visited
        ones = jnp.uint32(0) - ((jnp.uint32(k + 1) >> bit) & jnp.uint32(1))  # all-ones where bit b of k+1 is set
        return nf, visited | nf, planes | (nf[None] & ones)

    if max_depth is None:
        def body(carry):
            k, front, visited, planes = carry
            return (k + 1, *layer(k, front, visited, planes))

        _, _, visited, planes = lax.while_loop(lambda cr: jnp.any(cr[1] != 0), body, (jnp.int32(0), front, front, planes))
    else:
        _, visited, planes = lax.fori_loop(0, int(max_depth), lambda k, cr: layer(k, *cr), (front, front, planes))
    return visited, planes


def _bfs_planes_staged(free: Array, front: Array, nbits: int, max_depth: int | None, active: Array):
    """``_bfs_planes`` for sources that finish at different depths (or not at all: ``active`` (N,)
    False), with finished ones dropped from the work (``staged_while``). Same (visited, planes) for
    the active sources; an inactive source's field is empty (all +inf)."""
    n, h, wp = front.shape
    limit = h * wp * 32 if max_depth is None else int(max_depth)
    front = jnp.where(active[:, None, None], front, jnp.uint32(0))

    def step(items, alive, k):
        front, visited, planes = items
        nf = dilate4_packed(front) & ~visited
        nf = jnp.where(alive[:, None, None], nf, jnp.uint32(0))
        bit = jnp.arange(nbits, dtype=jnp.uint32).reshape((1, nbits, 1, 1))  # made here: no closed-over arrays
        ones = jnp.uint32(0) - ((jnp.uint32(k + 1) >> bit) & jnp.uint32(1))  # every live source is at depth k
        return (nf, visited | nf, planes | (nf[:, None] & ones)), jnp.any(nf != 0, axis=(1, 2)) & (k + 1 < limit), k + 1

    planes = jnp.zeros((n, nbits, h, wp), jnp.uint32)
    # blocked cells and pad columns start as visited: the wavefront needs no per-source mask beside it
    blocked = ~jnp.broadcast_to(free, front.shape)
    alive = jnp.any(front != 0, axis=(1, 2)) & (limit > 0)
    (_, visited, planes), _, _ = staged_while(step, (front, front | blocked, planes), alive, jnp.int32(0))
    return visited & ~blocked, jnp.moveaxis(planes, 1, 0)


def _planes_to_float(visited: Array, planes: Array, w: int) -> Array:
    # A reduction over the planes, not a sum of B terms: XLA fuses elementwise work into every
    # consumer, so a consumer reading a cell k times (a bit packing, a neighbour stencil) would redo
    # the B plane reads k times; a reduction is computed once.
    bit = jnp.arange(planes.shape[0], dtype=jnp.uint32).reshape((-1,) + (1,) * (planes.ndim - 1))
    dist = jnp.sum(unpack_cols(planes, w) << bit, axis=0, dtype=jnp.uint32)  # disjoint bits: the sum is their OR
    return jnp.where(unpack_cols(visited, w) != 0, dist.astype(jnp.float32), UNREACHABLE)


# Jitted so that a call outside jit compiles one program, not one per array operation (dozens at each new
# shape); inside a jitted caller it is inlined.
@partial(jax.jit, static_argnames="max_depth")
def bfs_fields(obstacles: Array, sources: Array, max_depth: int | None = None, active: Array | None = None) -> Array:
    """Unit-cost 4-connected BFS distance from each source cell (the shared engine).

    Args:
      obstacles: (H, W) bool.
      sources: (N, 2) int32 (row, col); a source on an obstacle gives an all-``inf`` field.
      max_depth: static; ``None`` runs the wavefront to exhaustion (``lax.while_loop``), an int
        stops after that many layers (``lax.fori_loop``; cells farther away hold ``inf``).
      active: optional (N,) bool: only those sources are searched (the other fields are all ``inf``),
        and a search that is done (exhausted or at ``max_depth``) stops costing (``staged_while``).
    Returns:
      (N, H, W) float32 distances, ``UNREACHABLE`` (+inf) where not reached.

    Layout: the frontier and visited set are (N, H, ceil(W/32)) uint32 words, and the distance of a
    cell is stored as B bit planes of the same shape (B = bits of the largest possible depth),
    written when the cell joins the frontier. A layer costs ~10 + 2B word operations per 32 cells,
    against ~10 byte-wide operations per cell for a bool frontier with a float32 distance array.
    """
    h, w = obstacles.shape
    deepest = h * w - 1 if max_depth is None else int(max_depth)
    free = pack_cols(~obstacles)[None]  # (1, H, Wp)
    front = packed_onehot(sources.shape[0], h, free.shape[-1], sources) & free
    nbits = max(1, deepest.bit_length())
    if active is None:
        visited, planes = _bfs_planes(free, front, nbits, max_depth)
    else:
        visited, planes = _bfs_planes_staged(free, front, nbits, max_depth, active)
    return _planes_to_float(visited, planes, w)


@jax.jit
def masked_bfs_fields(free: Array, sources: Array, active: Array | None = None) -> Array:
    """Unit BFS from ``sources[i]`` within its own cell mask ``free[i]``: (N, H, W) bool -> (N, H, W) float32
    (``inf`` where not reached; a source outside its mask gives an all-``inf`` field). ``active`` (N,):
    only those fields are searched (the others are all ``inf``), and each stops costing once done."""
    n, h, w = free.shape
    fp = pack_cols(free)
    front = packed_onehot(n, h, fp.shape[-1], sources) & fp
    nbits = max(1, (h * w - 1).bit_length())
    if active is None:
        visited, planes = _bfs_planes(fp, front, nbits, None)
    else:
        visited, planes = _bfs_planes_staged(fp, front, nbits, None, active)
    return _planes_to_float(visited, planes, w)


def distance_fields(obstacles: Array, goals: Array) -> Array:
    """Unit-cost BFS distance from every cell to each goal.

    Args:
      obstacles: (H, W) bool.
      goals: (N, 2) int32 (row, col).
    Returns:
      (N, H, W) float32: number of moves from the cell to the goal; ``UNREACHABLE`` (+inf) for
      obstacles and cells in another connected component.
    """
    return bfs_fields(obstacles, goals)


def weighted_distance_fields(obstacles: Array, goals: Array, weights: Array, active: Array | None = None) -> Array:
    """Weighted cost-to-go under per-agent vertex weights (Bellman relaxation to a fixed point).

    Args:
      obstacles: (H, W) bool.
      goals: (N, 2) int32 (row, col).
      weights: (N, H, W) float32 > 0, cost of entering each cell (1 everywhere = unit BFS). Values on
        obstacles are ignored (obstacles are never entered).
      active: optional (N,) bool; an inactive field is not computed and comes back all ``inf``.
    Returns:
      (N, H, W) float32 ``J(v) = min over paths v -> g of the sum of weights of the cells entered``
      (the start cell is not paid, the goal is); ``UNREACHABLE`` (+inf) for obstacles / other
      components.

    The relaxation starts from an upper bound instead of +inf: the unit BFS from the goal through the
    cells of weight exactly 1 (``masked_bfs_fields``; its hop counts are float sums of ones, so each
    is the float cost of a real path). That bound is exact wherever the best path avoids every cell of
    another weight, so only the cells whose best path pays a weight are still relaxed, for as many
    iterations as their path has hops up to its last such cell. Relaxation from any bound between the
    fixed point and the +inf start ends at the same fixed point, bit for bit (the updates are monotone
    in float32 too), and converged fields stop costing (``staged_while``).
    """
    n = goals.shape[0]
    on = jnp.ones((n,), bool) if active is None else active
    free = ~obstacles
    goal = _goal_onehot(obstacles.shape, goals, free) & on[:, None, None]
    w = jnp.where(free[None], weights.astype(jnp.float32), UNREACHABLE)
    unit = free[None] & (w == 1.0) & on[:, None, None]
    upper = masked_bfs_fields(unit, goals, on)  # all inf when the goal's own weight is not 1
    dist0 = jnp.where(goal, 0.0, upper).astype(jnp.float32)

    def step(items, alive, _):
        dist, w, fr = items
        new = jnp.where(fr, jnp.minimum(dist, _min4(w + dist)), UNREACHABLE)
        return (new, w, fr), jnp.any(new != dist, axis=(1, 2)), ()

    (dist, _, _), _, _ = staged_while(step, (dist0, w, jnp.broadcast_to(free, w.shape)), on)
    return dist


def weighted_distance_fields_reference(obstacles: Array, goals: Array, weights: Array) -> Array:
    """The plain joint Jacobi relaxation from +inf (the definition ``weighted_distance_fields`` is
    tested against, bit for bit)."""
    free = ~obstacles
    goal = _goal_onehot(obstacles.shape, goals, free)
    w = jnp.where(free[None], weights.astype(jnp.float32), UNREACHABLE)
    dist0 = jnp.where(goal, 0.0, UNREACHABLE).astype(jnp.float32)

    def body(carry):
        dist, _ = carry
        new = jnp.where(free[None], jnp.minimum(dist, _min4(w + dist)), UNREACHABLE)
        return new, jnp.any(new < dist)

    return lax.while_loop(lambda c: c[1], body, (dist0, jnp.bool_(True)))[0]


def next_cells(obstacles: Array, positions: Array) -> Array:
    """Successor cell of every action, POGEMA-style (a move into an obstacle or off the map stays).

    Args:
      obstacles: (H, W) bool.
      positions: (N, 2) int32.
    Returns:
      (N, 5, 2) int32: ``out[i, a]`` = cell agent i reaches with action a if nobody is in the way.
    """
    h, w = obstacles.shape
    cand = positions[:, None, :] + MOVES[None, :, :]
    inside = (cand[..., 0] >= 0) & (cand[..., 0] < h) & (cand[..., 1] >= 0) & (cand[..., 1] < w)
    rr = jnp.clip(cand[..., 0], 0, h - 1)
    cc = jnp.clip(cand[..., 1], 0, w - 1)
    ok = inside & ~obstacles[rr, cc]
    return jnp.where(ok[..., None], cand, positions[:, None, :])


def field_at(fields: Array, cells: Array) -> Array:
    """Gather field values. fields (N, H, W), cells (N, ..., 2) -> (N, ...)."""
    n = fields.shape[0]
    idx = jnp.arange(n).reshape((n,) + (1,) * (cells.ndim - 2))
    return fields[idx, cells[..., 0], cells[..., 1]]


def greedy_actions(fields: Array, obstacles: Array, positions: Array, weights: Array | None = None) -> Array:
    """The action that follows the shortest path, with the documented tie-break.

    The successor ``u`` minimises ``w(u) + J(u)`` (``w = 1`` when ``weights`` is None); ties go to the
    lowest action id in the order up(1), down(2), left(3), right(4). An agent already on its goal
    (``J == 0``), or with no finite successor, waits (0).

    Returns (N,) int32.
    """
    nxt = next_cells(obstacles, positions)[:, 1:]  # (N, 4, 2)
    cost = field_at(fields, nxt)
    if weights is not None:
        cost = cost + field_at(weights, nxt)
    else:
        cost = cost + 1.0
    here = field_at(fields, positions[:, None, :])[:, 0]
    moved = jnp.any(nxt != positions[:, None, :], axis=-1)
    cost = jnp.where(moved, cost, jnp.inf)
    best = jnp.argmin(cost, axis=1).astype(jnp.int32) + 1
    ok = (here > 0) & jnp.isfinite(here) & jnp.isfinite(jnp.min(cost, axis=1))
    return jnp.where(ok, best, 0)


def greedy_moves(fields: Array, obstacles: Array) -> Array:
    """The action ``greedy_actions`` (unit weights) takes from every cell, for every agent.

    Returns (N, H * W) uint8 action ids (``MOVES`` order: 0 = wait, 1..4 = up, down, left, right),
    one byte per cell. Same costs and tie-break as ``greedy_actions``, on whole fields at once.
    """
    n, h, w = fields.shape
    inf = jnp.array(jnp.inf, fields.dtype)
    # the moves of actions 1..4 (MOVES: up, down, left, right): the neighbour each enters (+inf off the grid)
    moves = [(int(dr), int(dc)) for dr, dc in MOVES_NP[1:]]
    blocked = jnp.stack([_shift(obstacles, dr, dc, True) for dr, dc in moves])  # a move into a wall or off the map
    cost = jnp.stack([_shift(fields, dr, dc, inf) for dr, dc in moves], 1) + 1.0
    cost = jnp.where(blocked[None], inf, cost)
    best = jnp.argmin(cost, axis=1)  # first minimiser = lowest action id
    ok = (fields > 0) & jnp.isfinite(fields) & jnp.isfinite(jnp.min(cost, axis=1))
    return jnp.where(ok, best + 1, 0).astype(jnp.uint8).reshape(n, h * w)


def distance_planes(fields: Array) -> Array:
    """Unit cost-to-go fields as packed bit planes, from which ``level_sets`` cuts any level cheaply.

    Args:
      fields: (N, H, W) float32 unit cost-to-go (integer hop counts or ``inf``).
    Returns:
      (N, B, H, ceil(W/32)) uint32, B = bits of H * W: plane b holds bit b of each cell's distance,
      ``inf`` stored as all ones (2**B - 1 > any finite distance). Pad columns hold 0.
    """
    n, h, w = fields.shape
    nbits = (h * w).bit_length()
    code = jnp.where(jnp.isfinite(fields), fields, 2.0 ** nbits - 1).astype(jnp.uint32)
    bit = jnp.arange(nbits, dtype=jnp.uint32).reshape((1, nbits, 1, 1))
    return pack_cols((code[:, None] >> bit) & jnp.uint32(1))  # 0 / 1 words: one fusion, no bool array


def level_sets(planes: Array, rows: Array, levels: Array) -> Array:
    """Packed ``{x : J_rows[i](x) == levels[i]}`` from ``distance_planes``.

    Args:
      planes: (N, B, H, Wp) uint32. rows: (P,) int32 field of each set. levels: (P,) finite
        integer-valued distances (float or int).
    Returns:
      (P, H, Wp) uint32; pad columns may be set where ``levels`` is 0 (mask them with the free cells).
    """
    nbits = planes.shape[1]
    want = levels.astype(jnp.uint32)[:, None] >> jnp.arange(nbits, dtype=jnp.uint32)
    flip = jnp.uint32(0) - ((want & jnp.uint32(1)) ^ jnp.uint32(1))  # all ones where the bit must be 0
    return jnp.bitwise_and.reduce(planes[rows] ^ flip[..., None, None], axis=1)


def _flat_steps(w: int) -> Array:
    """(5,) int32 flat cell offset of each action of ``MOVES`` on a map ``w`` wide."""
    return (MOVES[:, 0] * w + MOVES[:, 1]).astype(jnp.int32)


def shortest_path_rollout(
    fields: Array, obstacles: Array, positions: Array, horizon: int, weights: Array | None = None,
    moves: Array | None = None,
) -> Array:
    """Roll every agent ``horizon`` steps down its own field, ignoring other agents.

    Uses ``greedy_actions`` at each step (same tie-break), so an agent at its goal stays there.

    Args:
      fields: (N, H, W) float32 cost-to-go (unit or weighted).
      obstacles: (H, W) bool.
      positions: (N, 2) int32 start cells.
      horizon: static int, number of steps.
      weights: optional (N, H, W) entering costs that ``fields`` was computed with.
      moves: optional ``greedy_moves(fields, obstacles)`` (unit weights), computed once by a caller
        whose fields do not change (the rollout then reads only it).
    Returns:
      (N, horizon + 1, 2) int32, ``out[:, 0] = positions``.
    """

    if weights is None:  # one gather per step from the move table
        w = obstacles.shape[1]
        table = greedy_moves(fields, obstacles) if moves is None else moves
        steps = _flat_steps(w)
        rows = jnp.arange(positions.shape[0])

        def body_table(cell, _):
            nxt = cell + steps[table[rows, cell]]
            return nxt, nxt

        start = positions[:, 0] * w + positions[:, 1]
        _, flat = lax.scan(body_table, start, None, length=horizon)
        flat = jnp.concatenate([start[None], flat], axis=0).T
        return jnp.stack([flat // w, flat % w], axis=-1).astype(jnp.int32)
    if moves is not None:
        raise ValueError("moves is the unit-weight move table; a weighted rollout derives its own")

    def body(pos, _):
        a = greedy_actions(fields, obstacles, pos, weights)
        nxt = pos + MOVES[a]
        return nxt, nxt

    _, path = lax.scan(body, positions, None, length=horizon)
    return jnp.concatenate([positions[:, None], jnp.swapaxes(path, 0, 1)], axis=1)


distance_fields_jit = jax.jit(distance_fields)
weighted_distance_fields_jit = jax.jit(weighted_distance_fields)
