"""PIBT configuration generator with the swap operation, numba-compiled.

Written from the papers: Okumura et al., "Priority Inheritance with Backtracking for Iterative
Multi-agent Path Finding" (AIJ 2022) and Okumura, "Engineering LaCAM*" (AAMAS 2024), which adds the
*swap* operation: when the agent that occupies ``i``'s best next vertex must be passed in a narrow
passage (a corridor without room to step aside), ``i`` reverses its candidate order (steps back) and
pulls that agent behind it, so that the pair can later swap at a branching vertex.

One call of :func:`get_new_config` computes the next configuration of all agents from ``q_from``
under LaCAM's low-level constraints ``(who[k] must go to where[k])``, visiting the unconstrained
agents in ``order`` (highest priority first). Candidate next vertices of an agent are its neighbours
and its own vertex, sorted by BFS distance to its goal; ties prefer a vertex nobody occupies now (no
push needed), then a per-call uniform draw from a seeded xorshift generator (``rng``), so results are
deterministic for a seed.

All arrays are preallocated by the caller (see ``PibtWork``); vertex ids come from
``steam_jax.experts._grid.build_graph``. No vertex or swap conflict is ever produced: an agent only
takes a vertex nobody reserved for the next step, and never the vertex of an agent that moves into
its own current vertex.
"""

from __future__ import annotations

import numba as nb
import numpy as np

NO_AGENT = -1


@nb.njit(cache=True)
def _rand(rng):
    """xorshift64*: uniform float in [0, 1); ``rng`` is a (1,) uint64 state array (never zero)."""
    x = rng[0]
    x ^= x >> np.uint64(12)
    x ^= x << np.uint64(25)
    x ^= x >> np.uint64(27)
    rng[0] = x
    y = x * np.uint64(2685821657736338717)
    return (y >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@nb.njit(cache=True)
def _free_degree_step(v_pusher, v_puller, nbr, deg, occ_now, goals):
    """Count the exits of ``v_puller`` other than ``v_pusher`` (and dead ends parked at a goal).

    Returns ``(n, last)``: the number of usable exits and the last one found (-1 if none).
    """
    n = deg[v_puller]
    last = -1
    for k in range(4):
        u = nbr[v_puller, k]
        if u < 0:
            continue
        a = occ_now[u]
        if u == v_pusher or (deg[u] == 1 and a != NO_AGENT and goals[a] == u):
            n -= 1
        else:
            last = u
    return n, last


@nb.njit(cache=True)
def _swap_required(pusher, puller, v_pusher0, v_puller0, nbr, deg, dist, occ_now, goals):
    """Would ``pusher`` (at ``v_pusher0``) have to pass ``puller`` (at ``v_puller0``) in a corridor?

    Walks ahead along the pusher's shortest direction while the corridor has a single exit; if a
    branching vertex (two exits) is met there is room to give way and no swap is needed.
    """
    v_pusher = v_pusher0
    v_puller = v_puller0
    while dist[pusher, v_puller] < dist[pusher, v_pusher]:
        n, last = _free_degree_step(v_pusher, v_puller, nbr, deg, occ_now, goals)
        if n >= 2:
            return False
        if n <= 0:
            break
        v_pusher = v_puller
        v_puller = last
    return (dist[puller, v_pusher] < dist[puller, v_puller]) and (
        dist[pusher, v_pusher] == 0 or dist[pusher, v_puller] < dist[pusher, v_pusher]
    )


@nb.njit(cache=True)
def _swap_possible(v_pusher0, v_puller0, nbr, deg, occ_now, goals):
    """Can the pair be pulled back from ``v_puller0`` until a branching vertex is reached?"""
    v_pusher = v_pusher0
    v_puller = v_puller0
    while v_puller != v_pusher0:  # a cycle brings us back: no branching vertex on it
        n, last = _free_degree_step(v_pusher, v_puller, nbr, deg, occ_now, goals)
        if n >= 2:
            return True
        if n <= 0:
            return False
        v_pusher = v_puller
        v_puller = last
    return False


@nb.njit(cache=True)
def _swap_partner(i, best, q_from, q_to, nbr, deg, dist, occ_now, goals):
    """The agent that ``i`` should pull behind it (swap operation), or ``NO_AGENT``."""
    v = q_from[i]
    j = occ_now[best]
    if (
        j != NO_AGENT
        and j != i
        and q_to[j] == -1
        and _swap_required(i, j, v, q_from[j], nbr, deg, dist, occ_now, goals)
        and _swap_possible(q_from[j], v, nbr, deg, occ_now, goals)
    ):
        return j
    # "clear" operation (cf. push-and-swap): an agent behind i that must get past i's next vertex
    if best != v:
        for k in range(4):
            u = nbr[v, k]
            if u < 0:
                continue
            a = occ_now[u]
            if (
                a != NO_AGENT
                and best != q_from[a]
                and _swap_required(a, i, v, best, nbr, deg, dist, occ_now, goals)
                and _swap_possible(best, v, nbr, deg, occ_now, goals)
            ):
                return a
    return NO_AGENT


@nb.njit(cache=True)
def _pibt(i, q_from, q_to, occ_now, occ_next, nbr, deg, dist, goals, cand, tie, rng, use_swap):
    """Plan agent ``i``'s next vertex with priority inheritance and backtracking (recursive)."""
    v = q_from[i]
    # candidates: neighbours + stay, sorted by (distance to goal, random tie-breaker)
    m = 0
    for k in range(4):
        u = nbr[v, k]
        if u >= 0:
            cand[i, m] = u
            tie[u] = _rand(rng)
            m += 1
    cand[i, m] = v
    tie[v] = _rand(rng)
    m += 1
    # sort key: distance, then free-now before occupied (fewer pushes), then the random draw;
    # packed into tie[] as occupied + draw in [0, 2)
    for a in range(m):
        u = cand[i, a]
        if occ_now[u] != NO_AGENT and u != v:
            tie[u] += 1.0
    for a in range(1, m):  # insertion sort, m <= 5
        x = cand[i, a]
        dx = dist[i, x]
        tx = tie[x]
        b = a - 1
        while b >= 0 and (dist[i, cand[i, b]] > dx or (dist[i, cand[i, b]] == dx and tie[cand[i, b]] > tx)):
            cand[i, b + 1] = cand[i, b]
            b -= 1
        cand[i, b + 1] = x

    swap_agent = NO_AGENT
    if use_swap:
        swap_agent = _swap_partner(i, cand[i, 0], q_from, q_to, nbr, deg, dist, occ_now, goals)
        if swap_agent != NO_AGENT:
            # step back instead of forward: reverse the preference order
            lo, hi = 0, m - 1
            while lo < hi:
                t = cand[i, lo]
                cand[i, lo] = cand[i, hi]
                cand[i, hi] = t
                lo += 1
                hi -= 1

    for k in range(m):
        u = cand[i, k]
        if occ_next[u] != NO_AGENT:  # vertex conflict
            continue
        j = occ_now[u]
        if j != NO_AGENT and q_to[j] == v:  # swap conflict
            continue
        occ_next[u] = i
        q_to[i] = u
        if j != NO_AGENT and u != v and q_to[j] == -1:
            # priority inheritance: j must leave u
            if not _pibt(j, q_from, q_to, occ_now, occ_next, nbr, deg, dist, goals, cand, tie, rng, use_swap):
                continue
        if use_swap and k == 0 and swap_agent != NO_AGENT and q_to[swap_agent] == -1 and occ_next[v] == NO_AGENT:
            # pull the swap partner into the vertex i just left
            occ_next[v] = swap_agent
            q_to[swap_agent] = v
        return True
    # failed: stay (the caller backtracks)
    occ_next[v] = i
    q_to[i] = v
    return False


@nb.njit(cache=True)
def get_new_config(
    q_from, q_to, order, who, where, n_cons, occ_now, occ_next, nbr, deg, dist, goals, cand, tie, rng, use_swap
):
    """One PIBT step from ``q_from`` under constraints; writes ``q_to`` (N,) and returns success.

    Args:
      q_from: (N,) int32 current vertices.
      q_to: (N,) int32 output buffer (overwritten).
      order: (N,) int32 agents by decreasing priority.
      who, where: (>= n_cons,) int32 low-level constraints ``q_to[who[k]] = where[k]``.
      occ_now, occ_next: (V,) int32 scratch, all ``NO_AGENT`` on entry and on exit.
      nbr, deg, dist, goals: graph, (N, V) distances, (N,) goal vertices.
      cand: (N, 5) int32 scratch; tie: (V,) float64 scratch; rng: (1,) uint64 state.
      use_swap: enable the swap operation.
    Returns:
      True if every agent got a next vertex without conflicts and the constraints hold.
    """
    n = q_from.shape[0]
    for a in range(n):
        q_to[a] = -1
        occ_now[q_from[a]] = a
    ok = True
    for k in range(n_cons):
        a = who[k]
        u = where[k]
        if occ_next[u] != NO_AGENT:  # vertex conflict among constraints
            ok = False
            break
        b = occ_next[q_from[a]]
        if b != NO_AGENT and b == occ_now[u]:  # swap conflict among constraints
            ok = False
            break
        q_to[a] = u
        occ_next[u] = a
    if ok:
        for t in range(n):
            a = order[t]
            if q_to[a] == -1:
                if not _pibt(a, q_from, q_to, occ_now, occ_next, nbr, deg, dist, goals, cand, tie, rng, use_swap):
                    ok = False
                    break
    # reset scratch
    for a in range(n):
        occ_now[q_from[a]] = NO_AGENT
        if q_to[a] >= 0:
            occ_next[q_to[a]] = NO_AGENT
    return ok


class PibtWork:
    """Preallocated buffers for :func:`get_new_config` on one instance."""

    def __init__(self, nbr, deg, dist, goals, seed: int, use_swap: bool = True):
        n = goals.shape[0]
        v = nbr.shape[0]
        self.nbr, self.deg, self.dist, self.goals = nbr, deg, dist, goals
        self.occ_now = np.full(v, NO_AGENT, np.int32)
        self.occ_next = np.full(v, NO_AGENT, np.int32)
        self.cand = np.zeros((n, 5), np.int32)
        self.tie = np.zeros(v, np.float64)
        # splitmix64 of the seed, so that seeds 0, 1, 2 give unrelated streams (and never state 0)
        z = (int(seed) + 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
        z ^= z >> 31
        self.rng = np.array([z or 1], np.uint64)
        self.use_swap = bool(use_swap)

    def step(self, q_from, q_to, order, who, where, n_cons) -> bool:
        return get_new_config(
            q_from, q_to, order, who, where, n_cons, self.occ_now, self.occ_next, self.nbr, self.deg,
            self.dist, self.goals, self.cand, self.tie, self.rng, self.use_swap,
        )
