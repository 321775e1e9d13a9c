"""Minimum vertex cover of the residual conflict graph, inside jit, on fixed-size edge buffers.

Algorithm (one ``lax.while_loop`` then one enumeration; no host round trip):

1. Kernelise with the leaf rule, which is exact: if a vertex u has degree 1, some optimum contains
   its neighbour, so take it and delete its edges. Isolated vertices are dropped.
2. While the remaining graph has more than ``exact_limit`` vertices and no leaf, take a vertex of
   maximum degree (lowest id on ties): the greedy step, the only inexact one (``exact = False``).
3. The remaining graph (at most ``exact_limit`` vertices) is solved exactly by enumerating all
   ``2**exact_limit`` subsets (smallest cover; ties -> lowest subset bit mask).

The result is always a vertex cover; it is a minimum one whenever ``exact`` is True (always true on
forests and on graphs with at most ``exact_limit`` non-isolated vertices). The gap of the greedy
fallback is measured against scipy's MILP in experiments/steam_ablation.py.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
from jax import lax

from steam_jax.types import Array


def _degrees(edges: Array, alive: Array, num_nodes: int) -> Array:
    a = alive.astype(jnp.int32)
    deg = jnp.zeros((num_nodes,), jnp.int32)
    return deg.at[edges[:, 0]].add(a).at[edges[:, 1]].add(a)


def min_vertex_cover(edges: Array, valid: Array, num_nodes: int, exact_limit: int = 10) -> tuple[Array, Array]:
    """Vertex cover of the graph with the given edges.

    Args:
      edges: (K, 2) int32 endpoints in [0, num_nodes) (self loops are not expected).
      valid: (K,) bool, which rows are edges (duplicates allowed).
      num_nodes: static N.
      exact_limit: static; kernel size solved by enumeration (2**exact_limit subsets).
    Returns:
      cover: (N,) bool. exact: () bool, True if no greedy step was needed (then the cover is minimum).
    """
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

    cover0 = jnp.zeros((num_nodes,), bool)
    cover, alive, exact = lax.while_loop(cond, body, (cover0, valid, jnp.bool_(True)))

    if exact_limit == 0:
        return cover, exact & ~jnp.any(alive)
    # Exact enumeration on the kernel (<= exact_limit vertices left).
    deg = _degrees(edges, alive, num_nodes)
    (nodes,) = jnp.nonzero(deg > 0, size=exact_limit, fill_value=num_nodes)
    local = jnp.full((num_nodes + 1,), exact_limit, jnp.int32).at[nodes].set(jnp.arange(exact_limit, dtype=jnp.int32))
    la, lb = local[edges[:, 0]], local[edges[:, 1]]  # (K,) local ids of alive edges' ends
    masks = jnp.arange(1 << exact_limit, dtype=jnp.int32)
    bit = lambda l: ((masks[:, None] >> l[None, :]) & 1).astype(bool)  # noqa: E731
    ok = jnp.all(bit(la) | bit(lb) | ~alive[None, :], axis=1)  # (2**L,)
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
