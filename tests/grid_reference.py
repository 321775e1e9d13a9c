"""Plain-Python shortest paths on a 4-connected grid: the independent references the cost-to-go and
STEAM tests compare against."""

from __future__ import annotations

import heapq

import numpy as np

from steam_jax.types import MOVES_NP


def dijkstra_field(obst, goal, enter_cost):
    """J(v) = the least sum of ``enter_cost`` over the cells entered on a path v -> goal (the goal is
    paid, v is not); +inf where the goal cannot be reached (everywhere if the goal is a wall)."""
    h, w = obst.shape
    d = np.full((h, w), np.inf)
    if obst[goal]:
        return d
    d[goal] = 0.0
    pq = [(0.0, goal)]
    while pq:
        dv, (r, c) = heapq.heappop(pq)
        if dv > d[r, c]:
            continue
        for dr, dc in MOVES_NP[1:]:
            rr, cc = r + dr, c + dc
            # reverse edge: from (rr, cc) one enters (r, c), paying enter_cost[r, c]
            if 0 <= rr < h and 0 <= cc < w and not obst[rr, cc]:
                nd = dv + enter_cost[r, c]
                if nd < d[rr, cc]:
                    d[rr, cc] = nd
                    heapq.heappush(pq, (nd, (rr, cc)))
    return d
