"""Anytime plan refinement by large neighbourhood search (destroy k agents' paths, replan, keep if
not worse), numba space-time A* inside.

Written from the papers: Li et al., "Anytime Multi-Agent Path Finding via Large Neighborhood Search"
(IJCAI 2021) and Okumura et al., "Iterative Refinement for Real-Time Multi-Robot Path Planning"
(IROS 2021), the refiner that "Engineering LaCAM*" (AAMAS 2024) runs on LaCAM's plans.

* A plan is ``vpaths (Tmax + 1, N) int32`` vertex ids, padded by staying on the goal, with an
  occupancy table ``occ (Tmax + 1, V) int32`` (agent id or -1).
* One iteration removes the paths of ``k`` agents (a neighbourhood), replans them one by one in random
  order with space-time A* against all the other paths (prioritised planning: vertex and swap
  conflicts are forbidden, an agent may only stop on its goal once nobody else enters it later), and
  keeps the new paths iff the sum of arrival times did not increase; otherwise the old paths return.
  Every accepted plan is therefore conflict-free, and the cost never increases.
* Neighbourhoods (picked by adaptive weights, as in the LNS paper): *agent-based* (the most delayed
  agent plus agents that visit cells of its path), *map-based* (agents whose paths cross cells near a
  random branching vertex) and *random*.
"""

from __future__ import annotations

import heapq
import time

import numba as nb
import numpy as np

from steam_jax.experts._grid import UNREACHED

_S_BITS = 30  # state id bits in a heap key
_T_BITS = 12  # (tmax - t) bits: deeper states first among equal f


@nb.njit(cache=True)
def _arrival(vpaths, goals):
    """(N,) int32: 1 + last time step each agent is off its goal (0 if never)."""
    t1, n = vpaths.shape
    out = np.zeros(n, np.int32)
    for i in range(n):
        for t in range(t1 - 1, -1, -1):
            if vpaths[t, i] != goals[i]:
                out[i] = t + 1
                break
    return out


@nb.njit(cache=True)
def _set_occ(occ, vpaths, i, value):
    for t in range(vpaths.shape[0]):
        occ[t, vpaths[t, i]] = value


@nb.njit(cache=True)
def _st_astar(i, start, goal, occ, nbr, dist, vpaths, stamp, gen, parent, ub):
    """Space-time A* for agent ``i`` against ``occ`` (i's own path removed); writes ``vpaths[:, i]``.

    Returns the arrival time, or -1 if no path within the horizon ``occ.shape[0] - 1`` arriving by
    time ``ub`` exists (states with ``f > ub`` are pruned: such a path could not be accepted).
    ``stamp``/``parent`` are (Tmax + 1) * V scratch arrays; ``gen`` marks this search's entries.
    """
    tmax = occ.shape[0] - 1
    v_count = occ.shape[1]
    # the goal must stay free from the arrival on
    last = -1
    for t in range(tmax, -1, -1):
        if occ[t, goal] != -1:
            last = t
            break
    if last >= tmax:
        return -1
    heap = [np.int64(0)]
    heap.pop()
    s0 = start  # t = 0
    stamp[s0] = gen
    parent[s0] = -1
    f0 = max(dist[i, start], last + 1)
    if f0 > ub:
        return -1
    heapq.heappush(heap, (np.int64(f0) << (_S_BITS + _T_BITS)) | (np.int64(tmax) << _S_BITS) | np.int64(s0))
    mask = (np.int64(1) << _S_BITS) - 1
    found = -1
    while len(heap) > 0:
        key = heapq.heappop(heap)
        s = key & mask
        t = s // v_count
        v = s - t * v_count
        if v == goal and t > last:
            found = s
            break
        if t >= tmax:
            continue
        t1 = t + 1
        for k in range(5):
            u = v if k == 4 else nbr[v, k]
            if u < 0 or dist[i, u] >= UNREACHED:
                continue
            if occ[t1, u] != -1:  # vertex conflict
                continue
            if u != v:
                j = occ[t1, v]
                if j != -1 and occ[t, u] == j:  # swap conflict
                    continue
            s1 = t1 * v_count + u
            if stamp[s1] == gen:  # g = t1 for every way into (t1, u): first push is final
                continue
            stamp[s1] = gen
            parent[s1] = s
            f = t1 + dist[i, u]
            if f < last + 1:
                f = last + 1
            if f > ub:
                continue
            heapq.heappush(
                heap, (np.int64(f) << (_S_BITS + _T_BITS)) | (np.int64(tmax - t1) << _S_BITS) | np.int64(s1)
            )
    if found < 0:
        return -1
    t_arr = found // v_count
    s = found
    for t in range(t_arr, -1, -1):
        vpaths[t, i] = s - (s // v_count) * v_count
        s = parent[s]
    for t in range(t_arr + 1, tmax + 1):
        vpaths[t, i] = goal
    # arrival = 1 + last step off goal (t_arr itself may equal an earlier pass over the goal)
    return t_arr


@nb.njit(cache=True)
def _repair(agents, order, vpaths, occ, arrival, starts, goals, nbr, dist, stamp, gens, parent, backup):
    """Destroy-and-repair one neighbourhood; returns the cost change (<= 0) or 1 if rejected."""
    k = agents.shape[0]
    old = 0
    for a in range(k):
        i = agents[a]
        old += arrival[i]
        backup[:, a] = vpaths[:, i]
        _set_occ(occ, vpaths, i, -1)
    # lower bounds of the agents still to plan, so that each search gets a cost cap
    rest = 0
    for a in range(k):
        rest += dist[agents[a], starts[agents[a]]]
    new = 0
    ok = True
    done = 0
    for a in range(k):
        i = agents[order[a]]
        rest -= dist[i, starts[i]]
        gens[0] += 1
        ub = old - new - rest
        t_arr = _st_astar(i, starts[i], goals[i], occ, nbr, dist, vpaths, stamp, gens[0], parent, ub)
        if t_arr < 0:
            ok = False
            break
        _set_occ(occ, vpaths, i, i)
        done += 1
        new += t_arr
        if new > old:
            ok = False
            break
    if ok and new <= old:
        for a in range(k):
            i = agents[a]
            arrival[i] = 0
            for t in range(vpaths.shape[0] - 1, -1, -1):
                if vpaths[t, i] != goals[i]:
                    arrival[i] = t + 1
                    break
        return new - old
    # reject: remove the replanned ones, restore the old paths
    for a in range(done):
        _set_occ(occ, vpaths, agents[order[a]], -1)
    for a in range(k):
        i = agents[a]
        vpaths[:, i] = backup[:, a]
        _set_occ(occ, vpaths, i, i)
    return 1


def refine_plan(vpaths, s_v, g_v, nbr, deg, dist, *, deadline: float, seed: int, neighborhood: int = 8,
                slack: int = 32, max_iters: int | None = None):
    """Improve a feasible plan until ``deadline`` (``time.perf_counter()`` seconds).

    Args:
      vpaths: (T + 1, N) int32 vertex ids of a valid plan ending on the goals.
      s_v, g_v: (N,) int32 start / goal vertices; nbr (V, 4), deg (V,), dist (N, V): graph + BFS tables.
      deadline: absolute ``time.perf_counter()`` time to stop at.
      seed: RNG seed (neighbourhoods, replanning orders).
      neighborhood: agents replanned per iteration (capped at N).
      slack: extra time steps allowed beyond the input makespan.
      max_iters: optional iteration cap (tests).
    Returns:
      ``(vpaths (T' + 1, N) int32, iterations)`` with a sum of arrival times <= the input's.
    """
    n = vpaths.shape[1]
    v_count = nbr.shape[0]
    lower = dist[np.arange(n), s_v].astype(np.int64)
    t_in = vpaths.shape[0] - 1
    tmax = t_in + slack
    # heap keys pack (f, tmax - t, state); also keep the three (Tmax + 1, V) tables under ~600 MB
    if tmax >= (1 << _T_BITS) or (tmax + 1) * v_count >= min(1 << _S_BITS, 50_000_000) or n < 1:
        return vpaths, 0
    vp = np.empty((tmax + 1, n), np.int32)
    vp[: t_in + 1] = vpaths
    vp[t_in + 1 :] = vpaths[-1]
    occ = np.full((tmax + 1, v_count), -1, np.int32)
    for i in range(n):
        occ[np.arange(tmax + 1), vp[:, i]] = i
    arrival = _arrival(vp, g_v)
    stamp = np.zeros((tmax + 1) * v_count, np.int32)
    parent = np.zeros((tmax + 1) * v_count, np.int32)
    gens = np.zeros(1, np.int64)
    # neighbourhood sizes tried (adaptive weights, like the destroy heuristics)
    sizes = sorted({min(x, n) for x in (2, 4, neighborhood, 2 * neighborhood, 4 * neighborhood)})
    size_w = np.ones(len(sizes))
    backup = np.empty((tmax + 1, max(sizes) + 1), np.int32)
    rng = np.random.default_rng(seed)
    branching = np.nonzero(deg >= 3)[0]
    weights = np.ones(3)
    tabu = set()
    iters = 0
    while time.perf_counter() < deadline and (max_iters is None or iters < max_iters):
        delay = arrival - lower
        if delay.sum() == 0:
            break  # every agent on a shortest path: optimal
        iters += 1
        h = int(rng.choice(3, p=weights / weights.sum()))
        z = int(rng.choice(len(sizes), p=size_w / size_w.sum()))
        k = sizes[z]
        if h == 0:  # agent-based: a delayed agent and the agents that use cells of its path
            cand = [i for i in np.nonzero(delay > 0)[0] if i not in tabu]
            if not cand:
                tabu.clear()
                cand = list(np.nonzero(delay > 0)[0])
            a = int(cand[int(np.argmax(delay[cand] + rng.random(len(cand))))])
            tabu.add(a)
            cells = np.unique(vp[: arrival[a] + 1, a])
            others = np.unique(occ[:, cells])
            others = others[(others >= 0) & (others != a)]
            pick = rng.permutation(others)[: k - 1]
            group = np.concatenate([[a], pick])
        elif h == 1 and branching.size:  # map-based: around a random branching vertex
            v0 = int(rng.choice(branching))
            seen = {v0}
            frontier = [v0]
            agents = set()
            while frontier and len(agents) < k:
                nxt = []
                for v in frontier:
                    for j in occ[:, v]:
                        if j >= 0:
                            agents.add(int(j))
                    for u in nbr[v]:
                        if u >= 0 and u not in seen:
                            seen.add(int(u))
                            nxt.append(int(u))
                frontier = nxt
            group = np.array(list(agents))
            group = rng.permutation(group)[:k]
        else:  # random
            group = rng.choice(n, size=k, replace=False)
        if group.size < k:  # top up with random agents
            rest = np.setdiff1d(np.arange(n), group)
            group = np.concatenate([group, rng.permutation(rest)[: k - group.size]])
        group = group.astype(np.int32)
        order = rng.permutation(group.size).astype(np.int32)
        delta = _repair(group, order, vp, occ, arrival, s_v, g_v, nbr, dist, stamp, gens, parent, backup)
        # adaptive neighbourhood weights (reaction factor 0.1)
        gain = -delta if delta <= 0 else 0
        weights[h] = 0.9 * weights[h] + 0.1 * max(gain, 0.05)
        size_w[z] = 0.9 * size_w[z] + 0.1 * max(gain, 0.05)
        if gens[0] > (1 << 30):  # stamp wrap-around guard
            stamp[:] = 0
            gens[0] = 0
    t_end = int(arrival.max(initial=0))
    return vp[: t_end + 1].copy(), iters
