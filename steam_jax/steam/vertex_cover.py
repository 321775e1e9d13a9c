"""Minimum vertex cover of the residual conflict graph, inside jit, on fixed-size edge buffers.

Algorithm (one ``lax.while_loop`` then one enumeration; no host round trip):

0. Deduplicate the edges: the same pair (i, j) is listed once per offset h at which it conflicts, and
   a repeated edge would count twice in the degrees, hide every leaf and push forests into the
   greedy step. Rows are sorted by the pair id ``min * N + max`` inside the fixed (K,) buffer and
   only the first row of each pair stays. Then every edge with a *forbidden* endpoint (a parked
   agent, see ``SteamConfig.parked_agents``) puts its other endpoint into the cover: such a vertex
   is in every cover that avoids forbidden vertices.
1. Kernelise with the leaf rule, which is exact: if a vertex u has degree 1, some optimum contains
   its neighbour, so take it and delete its edges. Isolated vertices are dropped.
2. While the remaining graph has more than ``exact_limit`` vertices and no leaf, take a vertex of
   maximum degree (lowest id on ties): the greedy step, the only inexact one (``exact = False``).
3. The remaining graph (at most ``exact_limit`` vertices) is solved exactly by enumerating all
   ``2**exact_limit`` subsets (smallest cover; ties -> lowest subset bit mask).

The result is always a vertex cover (of the edges with at least one allowed endpoint); it is a
minimum one among the covers without forbidden vertices whenever ``exact`` is True (always true on
forests, listed once or several times, and on graphs with at most ``exact_limit`` non-isolated
vertices after step 0). The gap of the greedy
fallback is measured against scipy's MILP in experiments/studies/steam_ablation.py.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
from jax import lax

from steam_jax.ops import first_true, stable_argsort
from steam_jax.types import Array


def _degrees(edges: Array, alive: Array, num_nodes: int) -> Array:
    a = alive.astype(jnp.int32)
    deg = jnp.zeros((num_nodes,), jnp.int32)
    return deg.at[edges[:, 0]].add(a).at[edges[:, 1]].add(a)


def unique_edges(edges: Array, valid: Array, num_nodes: int) -> Array:
    """(K,) bool: ``valid`` restricted to the first row of each unordered pair {i, j} (static shapes)."""
    lo = jnp.minimum(edges[:, 0], edges[:, 1])
    hi = jnp.maximum(edges[:, 0], edges[:, 1])
    big = jnp.int32(num_nodes * num_nodes)
    pid = jnp.where(valid, lo * num_nodes + hi, big)  # invalid rows sort last
    order = stable_argsort(pid, num_nodes * num_nodes + 1)  # stable: the earliest row of a pair comes first
    sp = pid[order]
    first = jnp.concatenate([jnp.ones((1,), bool), sp[1:] != sp[:-1]]) & (sp < big)
    return jnp.zeros_like(valid).at[order].set(first)


def min_vertex_cover(
    edges: Array, valid: Array, num_nodes: int, exact_limit: int = 10, forbidden: Array | None = None
) -> tuple[Array, Array]:
    """Vertex cover of the graph with the given edges.

    Args:
      edges: (K, 2) int32 endpoints in [0, num_nodes) (self loops are not expected).
      valid: (K,) bool, which rows are edges (a pair may be listed several times, in either order;
        it is counted once).
      num_nodes: static N.
      exact_limit: static; kernel size solved by enumeration (2**exact_limit subsets).
      forbidden: optional (N,) bool, vertices that must not be chosen; an edge with one forbidden
        endpoint forces the other one, an edge with two forbidden endpoints is left uncovered.
    Returns:
      cover: (N,) bool. exact: () bool, True if no greedy step was needed (then the cover is minimum
      among the covers without forbidden vertices).
    """
    valid = unique_edges(edges, valid, num_nodes)
    cover0 = jnp.zeros((num_nodes,), bool)
    if forbidden is not None:
        bad0, bad1 = forbidden[edges[:, 0]], forbidden[edges[:, 1]]
        force = jnp.where(valid & bad0 & ~bad1, edges[:, 1], jnp.where(valid & bad1 & ~bad0, edges[:, 0], num_nodes))
        cover0 = cover0.at[force].set(True, mode="drop")
        valid = valid & ~(bad0 & bad1) & ~cover0[edges[:, 0]] & ~cover0[edges[:, 1]]
    touched = lambda v: (edges[:, 0] == v) | (edges[:, 1] == v)  # noqa: E731

    def cond(c):
        _, alive, _ = c
        deg = _degrees(edges, alive, num_nodes)
        return jnp.any(alive) & (jnp.sum(deg > 0) > exact_limit)

    def body(c):
        cover, alive, exact = c
        deg = _degrees(edges, alive, num_nodes)
        leaf = deg == 1
        has_leaf = jnp.any(leaf)
        u = jnp.argmax(leaf)  # lowest-id leaf
        # its unique alive edge and the other endpoint
        e = jnp.argmax(alive & touched(u))
        nb = jnp.where(edges[e, 0] == u, edges[e, 1], edges[e, 0])
        greedy = jnp.argmax(deg)  # max degree, lowest id on ties
        pick = jnp.where(has_leaf, nb, greedy)
        return cover.at[pick].set(True), alive & ~touched(pick), exact & has_leaf

    cover, alive, exact = lax.while_loop(cond, body, (cover0, valid, jnp.bool_(True)))

    if exact_limit == 0:
        return cover, exact & ~jnp.any(alive)
    # Exact enumeration on the kernel (<= exact_limit vertices left).
    deg = _degrees(edges, alive, num_nodes)
    (nodes,) = jnp.nonzero(deg > 0, size=exact_limit, fill_value=num_nodes)
    local = jnp.full((num_nodes + 1,), exact_limit, jnp.int32).at[nodes].set(jnp.arange(exact_limit, dtype=jnp.int32))
    # The kernel's edges are distinct pairs of its <= L vertices: at most L (L - 1) / 2 of them, so
    # the subsets are checked against those rows only, not the whole (K,) buffer.
    rows = max(1, exact_limit * (exact_limit - 1) // 2)
    sel = first_true(alive, rows)
    live = jnp.arange(rows) < jnp.sum(alive, dtype=jnp.int32)
    la, lb = local[edges[sel, 0]], local[edges[sel, 1]]  # local ids of the alive edges' ends
    masks = jnp.arange(1 << exact_limit, dtype=jnp.int32)
    bit = lambda idx: ((masks[:, None] >> idx[None, :]) & 1).astype(bool)  # noqa: E731
    ok = jnp.all(bit(la) | bit(lb) | ~live[None, :], axis=1)  # (2**L,)
    size = jnp.sum(((masks[:, None] >> jnp.arange(exact_limit)[None]) & 1), axis=1)
    best = jnp.argmin(jnp.where(ok, size, exact_limit + 1)).astype(jnp.int32)
    chosen = ((best >> jnp.arange(exact_limit)) & 1).astype(bool)
    cover = cover.at[nodes].max(chosen, mode="drop")
    return cover, exact


def brute_force_cover_size(edges, num_nodes: int) -> int:
    """Reference: minimum cover size by exhaustive search (host, tiny graphs only)."""
    edges = [tuple(e) for e in edges]
    if not edges:
        return 0
    for size in range(num_nodes + 1):
        for subset in itertools.combinations(range(num_nodes), size):
            s = set(subset)
            if all(a in s or b in s for a, b in edges):
                return size
    return num_nodes


def milp_cover_size(edges, num_nodes: int) -> int:
    """Reference: minimum cover size by scipy's MILP (host; the paper's 'small integer program')."""
    import numpy as np
    from scipy.optimize import Bounds, LinearConstraint, milp

    edges = np.asarray(edges, dtype=int).reshape(-1, 2)
    if len(edges) == 0:
        return 0
    a = np.zeros((len(edges), num_nodes))
    a[np.arange(len(edges)), edges[:, 0]] = 1
    a[np.arange(len(edges)), edges[:, 1]] = 1
    res = milp(
        c=np.ones(num_nodes),
        constraints=LinearConstraint(a, lb=1, ub=np.inf),
        integrality=np.ones(num_nodes),
        bounds=Bounds(0, 1),
    )
    return int(round(res.fun))


min_vertex_cover_jit = jax.jit(min_vertex_cover, static_argnames=("num_nodes", "exact_limit"))
unique_edges_jit = jax.jit(unique_edges, static_argnames=("num_nodes",))
