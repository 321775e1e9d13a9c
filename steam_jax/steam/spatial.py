"""Spatial module: exact single-vertex probes and the per-agent corrected cost-to-go.

Probe of agent r at vertex v (v on r's predicted shortest path): with a single-vertex penalty
``w^ = w + Lambda * 1[u = v]`` (static unit weights ``w``),

    J^(w^)(p, g) = min(d_{G - v}(p, g), d(p, v) + Lambda + d(v, g)) = min(d_{G - v}(p, g), J(p) + Lambda)

because v lies on a shortest path of r. The penalised shortest path *changes* (avoids v) iff
``d_{G-v}(p, g) < J(p) + Lambda``; an exact tie keeps the old path (documented tie-break). The detour
cost is ``D = J^(w^)(p, g) - J(p)``; an equal-length alternative gives D = 0 (and phi(0) = 0).
Special cases: ``v == g`` (the goal itself is penalised) and ``v == p`` (a parked agent) never change.

All probes of an update run as ONE batched BFS from the agents' positions on the grid with the
probed vertex removed (``lax.while_loop`` over layers). A probe stops once it reached the level set
``{x != v: J(x) = J(v)}`` (from there the goal is J(v) moves away whatever v), exhausted its component
or passed ``J(p) + Lambda``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from steam_jax import cost2go
from steam_jax.ops import stable_argsort
from steam_jax.types import Array


def avoid_distance(obstacles: Array, sources: Array, targets: Array, removed: Array, bound: Array) -> Array:
    """Batched unit BFS distance from ``sources`` to ``targets`` on the grid minus one cell per probe.

    The wavefront runs on bit-packed rows (32 cells per uint32 word), about 30x fewer elements than
    a bool grid, which is what makes probing every congestion point cheap.

    Args:
      obstacles: (H, W) bool.
      sources, targets, removed: (B, 2) int32 cells.
      bound: (B,) float32; a probe stops once its BFS depth reaches ``bound`` (then reports +inf).
    Returns:
      (B,) float32 hop count, ``+inf`` if the target is unreachable without ``removed`` (or farther
      than ``bound``, or ``removed`` is the source or the target).
    """
    h, w = obstacles.shape
    sets = cost2go.packed_onehot(sources.shape[0], h, -(-w // 32), targets)
    return avoid_set_distance(obstacles, sources, sets, removed, bound, jnp.zeros(bound.shape, jnp.float32))


def avoid_set_distance(obstacles: Array, sources: Array, targets: Array, removed: Array, bound: Array,
                       offset: Array) -> Array:
    """``offset`` + the batched unit BFS distance from ``sources`` to the nearest cell of a target set,
    on the grid minus one cell per probe (``avoid_distance`` with sets of targets).

    Args:
      obstacles: (H, W) bool. sources, removed: (B, 2) int32 cells.
      targets: (B, H, ceil(W/32)) uint32 packed target sets (``cost2go.pack_cols``); the removed cell
        is never a target.
      bound: (B,) float32; a probe stops once ``offset`` + its BFS depth reaches ``bound`` (then
        reports +inf). offset: (B,) float32, integer-valued.
    Returns:
      (B,) float32 ``offset`` + hop count, ``+inf`` if no target is reachable without ``removed`` (or
      none is nearer than ``bound``, or ``removed`` is the source).
    """
    h, w = obstacles.shape
    nw = -(-w // 32)
    b = sources.shape[0]
    free = cost2go.pack_cols(~obstacles)[None]  # (1, H, NW)
    blocked = cost2go.packed_onehot(b, h, nw, removed)
    src = cost2go.packed_onehot(b, h, nw, sources) & free & ~blocked
    targets = targets & free & ~blocked

    def reached(front, targets):
        return jnp.any((front & targets) != 0, axis=(1, 2))

    found0 = reached(src, targets)
    dist0 = jnp.where(found0, offset, jnp.inf).astype(jnp.float32)

    def alive(front, found, k, bound, offset):
        nonempty = jnp.any(front != 0, axis=(1, 2))
        return ~found & nonempty & (k.astype(jnp.float32) + offset < bound)

    def step(items, run, k):
        front, visited, found, dist, targets, bound, offset = items
        nf = cost2go.dilate4_packed(front) & ~visited
        nf = jnp.where(run[:, None, None], nf, jnp.uint32(0))
        hit = reached(nf, targets)
        dist = jnp.where(hit & ~found, (k + 1).astype(jnp.float32) + offset, dist)
        found = found | hit
        items = (nf, visited | nf, found, dist, targets, bound, offset)
        return items, alive(nf, found, k + 1, bound, offset), k + 1

    # Probes finish at different depths; finished ones drop out of the work (bit-identical). The
    # obstacles, the pad columns and the removed cell start as visited, so the wavefront needs no
    # per-probe map beside it (the step reads only its arguments).
    k0 = jnp.int32(0)
    items = (src, src | blocked | ~free, found0, dist0, targets, bound, offset)
    start = alive(src, found0, k0, bound, offset) & jnp.any(targets != 0, axis=(1, 2))  # no target: +inf at once
    items, _, _ = cost2go.staged_while(step, items, start, k0)
    found, dist = items[2], items[3]
    return jnp.where(found, dist, jnp.inf)


@jax.named_scope("steam_probes")  # the profile's parts (steam_speed.py --trace)
def probe(
    obstacles: Array,
    fields: Array,
    positions: Array,
    goals: Array,
    agents: Array,
    cells: Array,
    valid: Array,
    penalty: Array,
    prev: Array | None = None,
    planes: Array | None = None,
) -> tuple[Array, Array]:
    """Probe every (agent, vertex) pair of the buffer.

    Args:
      obstacles: (H, W) bool. fields: (N, H, W) static unit cost-to-go. positions, goals: (N, 2).
      agents: (P,) int32 probed agents. cells: (P, 2) probed vertices (each on that agent's path).
      valid: (P,) bool. penalty: () Lambda.
      prev: optional (P, 2), the cell before ``cells`` on the agent's predicted shortest path. When
        it has another neighbour one step nearer the goal, a path of the same length J(p) passes
        that neighbour instead (a shortest path meets each distance from the goal once), so
        ``d_{G-v}(p, g) = J(p)`` without a search. Speed only: the results are the same.
      planes: optional ``cost2go.distance_planes(fields)``, for a caller whose fields do not change
        (computed here otherwise). Speed only.
    Returns:
      changed: (P,) bool, the penalised shortest path avoids the vertex.
      detour: (P,) float32 ``D = J^(w^)(p, g) - J(p)`` (``Lambda`` where unchanged).
    """
    p = positions[agents]
    j_here = fields[agents, p[:, 0], p[:, 1]]
    at_v = jnp.all(p == cells, axis=-1)
    ok = valid & jnp.isfinite(j_here) & ~at_v
    # A probe depends only on (agent, vertex): a pair that occurs several times (several partners
    # at one cell, or one cell at several offsets) is searched once, by its first occurrence.
    h, w = obstacles.shape
    n = fields.shape[0]
    key = jnp.where(ok, agents * (h * w) + cells[:, 0] * w + cells[:, 1], n * h * w)
    order = stable_argsort(key, n * h * w + 1)
    sk = key[order]
    pos = jnp.arange(key.shape[0])
    head = jnp.concatenate([jnp.ones((1,), bool), sk[1:] != sk[:-1]])
    rep = jnp.zeros_like(order).at[order].set(order[lax.cummax(jnp.where(head, pos, 0))])
    first = ok & (rep == pos)
    if prev is None:
        side = jnp.zeros_like(ok)
    else:  # another neighbour of prev one step nearer the goal: an equal-length path avoids v
        nbr = cost2go.next_cells(obstacles, prev)[:, 1:]  # (P, 4, 2); a blocked move stays on prev
        j_prev = fields[agents, prev[:, 0], prev[:, 1]]
        j_nbr = fields[agents[:, None], nbr[..., 0], nbr[..., 1]]
        side = jnp.isfinite(j_prev) & (jnp.sum(j_nbr == (j_prev - 1.0)[:, None], axis=1) >= 2)
    # Every path from p to g crosses the level set L = {x: J(x) = J(v)} (J changes by at most 1 per
    # move), and from any x != v in L a shortest path of length J(v) avoids v (its other cells are
    # nearer the goal than v). So for J(v) < J(p): d_{G-v}(p, g) = J(v) + d_{G-v}(p, L - {v}), a BFS
    # from p that stops J(v) layers before the goal; and none at all where v is the only cell of L
    # (a cut vertex: no detour), which is common. Otherwise (not on the descent) L = {g}, J(g) = 0.
    j_v = fields[agents, cells[:, 0], cells[:, 1]]
    level = jnp.where(j_v < j_here, j_v, 0.0)
    planes = cost2go.distance_planes(fields) if planes is None else planes
    sets = cost2go.level_sets(planes, agents, level)
    bound = jnp.where(first & ~side, j_here + penalty, 0.0)
    d_set = avoid_set_distance(obstacles, p, sets, cells, bound, level)
    d_avoid = jnp.where(side, j_here, d_set[rep])
    changed = ok & (d_avoid < j_here + penalty)
    j_hat = jnp.minimum(d_avoid, j_here + penalty)
    detour = jnp.where(changed, j_hat - j_here, penalty)
    return changed, detour


def phi(detour: Array, scale: Array, kind: str) -> Array:
    """Spatial penalty phi(D): scale * D**2 ('square', paper) or scale * D ('linear')."""
    return scale * (detour * detour if kind == "square" else detour)


def choose_interventions(changed: Array, detour: Array) -> tuple[Array, Array]:
    """Per point: which involved agent gets the intervention.

    Args:
      changed, detour: (K, 2) probe results for the two agents of each point.
    Returns:
      spatial: (K,) bool, at least one agent can re-route (else the point is temporal).
      choice: (K,) int32 in {0, 1}: index into the pair of the agent with the smaller D among those
        whose path changes (ties -> the first agent, i < j).
    """
    d = jnp.where(changed, detour, jnp.inf)
    choice = jnp.where(d[:, 1] < d[:, 0], 1, 0).astype(jnp.int32)
    return jnp.any(changed, axis=1), choice


def penalty_weights(num_agents: int, shape, agents: Array, cells: Array, values: Array, mask: Array) -> Array:
    """(N, H, W) float32 penalties: ``pen[k, v] = max`` of the values of k's interventions at v.

    S_i^t is a *set* of (v, D) pairs and D depends only on (agent, vertex), so a vertex chosen by
    several points is penalised once (scatter-max).
    """
    h, w = shape
    flat = cells[:, 0] * w + cells[:, 1]
    rows = jnp.where(mask, agents, num_agents)  # out-of-range rows are dropped
    pen = jnp.zeros((num_agents, h * w), jnp.float32).at[rows, flat].max(values, mode="drop")
    return pen.reshape(num_agents, h, w)


@jax.named_scope("steam_fields")  # the profile's parts (steam_speed.py --trace)
def corrected_fields(
    obstacles: Array, goals: Array, fields: Array, pen: Array, priority: Array, max_rerouted: int,
    form: str = "enter",
) -> tuple[Array, Array, Array]:
    """Weighted cost-to-go ``J^(w^t)`` with ``w^t = 1 + pen`` for the re-routed agents.

    ``form='enter'``: ``cost2go.weighted_distance_fields`` as is (a cell's own weight is paid by the
    agent entering it, so a penalised cell keeps its static value). ``form='exit'``: ``J(u) + pen(u)
    - pen(g)``, the cost of the path when every cell is paid on leaving it; the same paths are
    shortest, ``J(g) = 0``, unit weights give BFS, and a penalised cell is more expensive than the
    neighbour that would enter it, so descending the field avoids it.

    Args:
      priority: (N,) int32, smaller = more urgent (index of the agent's earliest intervention);
        ``>= big`` (any value >= the number of points) means not re-routed.
      max_rerouted: static buffer size: at most this many agents (most urgent first) are recomputed;
        the others keep ``fields`` bit for bit.
    Returns:
      fields (N, H, W), applied (N,) bool (re-routed agents whose field was recomputed),
      dropped () int32 (re-routed agents beyond the buffer).
    """
    n = fields.shape[0]
    m = min(max_rerouted, n)
    big = jnp.iinfo(jnp.int32).max
    order = jnp.argsort(priority, stable=True)[:m]
    wanted = priority < big
    slot_ok = wanted[order]
    if form not in ("enter", "exit"):
        raise ValueError(f"unknown corrected field form {form!r}; expected 'enter' or 'exit'")

    def one(obst, g, p, live):
        f = cost2go.weighted_distance_fields(obst, g[None], 1.0 + p[None], live[None])[0]
        return f + p - p[g[0], g[1]] if form == "exit" else f  # +inf stays +inf on obstacles

    # only the re-routed slots are solved, a block of them at a time, pooled over a batch's episodes,
    # each straight into its agent's row of the fields
    rows = jnp.where(slot_ok, order, n)
    out = cost2go.live_map(lambda sh, tb, live: jax.vmap(one)(sh[0], *tb, live), (obstacles,), (goals, pen),
                           order, slot_ok, fields, order)
    applied = jnp.zeros((n,), bool).at[rows].set(True, mode="drop")
    dropped = jnp.sum(wanted, dtype=jnp.int32) - jnp.sum(applied, dtype=jnp.int32)
    return out, applied, dropped
