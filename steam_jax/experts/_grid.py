"""Grid -> graph conversion and per-agent BFS distance tables for the expert solvers (host side).

The free cells of an ``(H, W)`` obstacle grid are numbered ``0..V-1`` in row-major order. The graph is
stored as ``nbr (V, 4) int32`` (neighbour vertex ids in the action order up, down, left, right, ``-1``
for a wall / the border) plus ``deg (V,) int32``. Distances are ``(N, V) int32`` move counts to each
agent's goal, ``UNREACHED`` for vertices in another connected component.
"""

from __future__ import annotations

import numba as nb
import numpy as np

#: distance sentinel for "cannot reach the goal" (large, but sums of N of them do not overflow int64).
UNREACHED = np.int32(1 << 24)


def build_graph(obstacles: np.ndarray):
    """Number the free cells of a grid and list their 4-neighbours.

    Args:
      obstacles: (H, W) bool, True = obstacle.
    Returns:
      ``(cell_id (H, W) int32 with -1 on obstacles, cells (V, 2) int32 (row, col), nbr (V, 4) int32,
      deg (V,) int32)``. ``nbr[v, k]`` is the vertex reached by action ``k + 1`` (up, down, left,
      right) or -1.
    """
    free = ~np.asarray(obstacles, dtype=bool)
    h, w = free.shape
    cell_id = np.full((h, w), -1, np.int32)
    cells = np.argwhere(free).astype(np.int32)
    cell_id[cells[:, 0], cells[:, 1]] = np.arange(len(cells), dtype=np.int32)
    padded = np.full((h + 2, w + 2), -1, np.int32)
    padded[1:-1, 1:-1] = cell_id
    r, c = cells[:, 0] + 1, cells[:, 1] + 1
    nbr = np.stack(
        [padded[r - 1, c], padded[r + 1, c], padded[r, c - 1], padded[r, c + 1]], axis=1
    ).astype(np.int32)
    deg = (nbr >= 0).sum(axis=1).astype(np.int32)
    return cell_id, cells, nbr, deg


@nb.njit(cache=True)
def distance_tables(nbr, goals):
    """BFS distance from every vertex to each agent's goal.

    Args:
      nbr: (V, 4) int32 neighbour table from ``build_graph``.
      goals: (N,) int32 goal vertex ids.
    Returns:
      (N, V) int32 number of moves to the goal, ``UNREACHED`` if in another component.
    """
    n = goals.shape[0]
    v_count = nbr.shape[0]
    dist = np.full((n, v_count), UNREACHED, np.int32)
    queue = np.empty(v_count, np.int32)
    for i in range(n):
        g = goals[i]
        # agents sharing a goal vertex cannot happen (validated), but reuse is cheap anyway
        dist[i, g] = 0
        queue[0] = g
        head, tail = 0, 1
        while head < tail:
            u = queue[head]
            head += 1
            du = dist[i, u] + 1
            for k in range(4):
                v = nbr[u, k]
                if v >= 0 and dist[i, v] > du:
                    dist[i, v] = du
                    queue[tail] = v
                    tail += 1
    return dist
