"""LaCAM / LaCAM* high-level search over configurations (host side, numba PIBT inside).

Written from the papers: Okumura, "LaCAM: Search-Based Algorithm for Quick Multi-Agent Pathfinding"
(AAAI 2023); "Improving LaCAM for Scalable Eventually Optimal Multi-Agent Pathfinding" (LaCAM*,
IJCAI 2023); "Engineering LaCAM*: Towards Real-Time, Large-Scale, and Near-Optimal Multi-Agent
Pathfinding" (AAMAS 2024).

* High-level nodes are configurations (one vertex per agent). The open list is a stack (depth-first),
  the explored table maps a configuration's bytes to its node, so no configuration is expanded twice.
* Each high-level node owns a lazily grown *low-level constraint tree*: a queue of constraint sets
  ``{agent order[0] -> v0, ..., order[d-1] -> v_{d-1}}``. Every visit of a node pops one constraint
  set, pushes its children (the next agent in priority order, each of its neighbours and its own
  vertex, in random order) and asks PIBT (with the swap operation) for a successor that satisfies it.
  A node is dropped from the open stack once its tree is exhausted, which makes the search complete:
  if no solution exists the search space empties and :class:`NoSolutionError` says so.
* Priorities (LaCAM): initially ``dist(start, goal) / N``; in a successor, an agent not on its goal
  gets +1, an agent on its goal keeps only the fractional part. PIBT visits agents by decreasing
  priority, so agents that have been away from their goals for longer get to push first.
* LaCAM* (``lacam_star=True``): nodes carry ``g`` (sum-of-costs so far; an agent pays 1 per step unless
  it stays on its goal), ``h`` (sum of BFS distances) and the set of neighbours seen. Reaching a
  known configuration adds an edge and rewires ``g``/parents by a Dijkstra sweep; after the first
  solution the search keeps going (nodes with ``f >= f(goal)`` are pruned) until the time limit or
  until the open stack empties, in which case the plan is optimal for that cost model.
"""

from __future__ import annotations

import dataclasses
import random
import time
from collections import deque

import numpy as np

from steam_jax.experts._grid import UNREACHED, build_graph, distance_tables
from steam_jax.experts.pibt import PibtWork
from steam_jax.experts.refine import refine_plan
from steam_jax.maps import as_obstacles, check_cells, integer_cells


class NoSolutionError(RuntimeError):
    """The instance has no solution, or none was found within the time limit.

    Attributes:
      reason: ``"unreachable"`` (a goal lies in another connected component than its start),
        ``"exhausted"`` (the complete search visited every reachable configuration: unsolvable) or
        ``"timeout"`` (``time_limit`` ran out first).
      explored: number of configurations generated before giving up (0 for ``"unreachable"``).
    """

    def __init__(self, message: str, reason: str, explored: int = 0):
        super().__init__(message)
        self.reason = reason
        self.explored = explored


@dataclasses.dataclass(frozen=True)
class Solution:
    """A feasible MAPF plan.

    Attributes:
      paths: (T + 1, N, 2) int32 (row, col); ``paths[0]`` = starts, ``paths[T]`` = goals. Agents that
        arrive early are padded by staying on their goal. Consecutive rows differ by a wait or one
        4-neighbour move per agent, with no vertex and no swap conflicts.
      solved: always True for a returned plan (failures raise :class:`NoSolutionError`).
      soc: sum over agents of the time of the last arrival on the goal (0 for an agent that starts on
        its goal and never leaves), i.e. POGEMA's SoC when the plan is replayed.
      makespan: T, the largest arrival time.
      runtime: wall-clock seconds spent in :func:`solve` (including the distance tables).
      nodes: number of high-level nodes (distinct configurations) generated.
      lower_bound: sum over agents of the BFS distance start -> goal (a lower bound on ``soc``).
      optimal: True when LaCAM* exhausted its search (``lacam_star=True`` only): the plan minimises
        the sum of per-step costs (1 per agent per step unless it stays on its goal) before refinement.
      refine_iterations: LNS iterations run by ``refine=True`` (0 otherwise).
    """

    paths: np.ndarray
    solved: bool
    soc: int
    makespan: int
    runtime: float
    nodes: int
    lower_bound: int
    optimal: bool = False
    refine_iterations: int = 0


class _HNode:
    __slots__ = ("q", "parent", "g", "h", "order", "prio", "tree", "neighbors")

    def __init__(self, q, parent, g, h, prio):
        self.q = q
        self.parent = parent
        self.g = g
        self.h = h
        self.prio = prio
        # stable sort by decreasing priority
        self.order = np.argsort(-prio, kind="stable").astype(np.int32)
        # low-level nodes: (parent_lnode, who, where, depth); the root has depth 0
        self.tree = deque([(None, -1, -1, 0)])
        self.neighbors = set()


def _check_inputs(obstacles, starts, goals, time_limit):
    obstacles = as_obstacles(obstacles)
    h, w = obstacles.shape
    out = []
    for name, arr in (("starts", starts), ("goals", goals)):
        a = np.asarray(arr)
        if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 1:
            raise ValueError(f"{name} must have shape (N, 2) with N >= 1, got {a.shape}")
        a = integer_cells(name, a)
        check_cells(obstacles, a, name)
        flat = a[:, 0] * w + a[:, 1]
        uniq, first, counts = np.unique(flat, return_index=True, return_counts=True)
        if (counts > 1).any():
            cell = uniq[np.argmax(counts > 1)]
            dup = np.nonzero(flat == cell)[0]
            raise ValueError(f"{name} of agents {dup.tolist()} share the cell {(int(cell // w), int(cell % w))}")
        out.append(a.astype(np.int32))
    if out[0].shape[0] != out[1].shape[0]:
        raise ValueError(f"starts has {out[0].shape[0]} agents but goals has {out[1].shape[0]}")
    if not (np.isfinite(time_limit) and time_limit > 0):
        raise ValueError(f"time_limit must be a positive number of seconds, got {time_limit}")
    return obstacles, out[0], out[1]


def _lacam_search(s_v, g_v, nbr, deg, dist, *, seed, deadline, use_swap, restart_prob, lacam_star):
    """One LaCAM (or LaCAM*) search. Returns ``(vpaths (T + 1, N) int32 or None, explored, exhausted)``."""
    n = s_v.shape[0]
    ar = np.arange(n)
    d0 = dist[ar, s_v]
    work = PibtWork(nbr, deg, dist, g_v, seed=seed, use_swap=use_swap)
    rng = random.Random(seed)
    who = np.zeros(n, np.int32)
    where = np.zeros(n, np.int32)
    nbr_lists = [[int(u) for u in row if u >= 0] for row in nbr]

    def h_of(q):
        return int(dist[ar, q].sum())

    def edge_cost(qa, qb):
        return int(np.count_nonzero((qa != g_v) | (qb != g_v)))

    root = _HNode(s_v.copy(), None, 0, h_of(s_v), d0.astype(np.float64) / n)
    explored = {s_v.tobytes(): root}
    open_stack = [root]
    goal_node = None
    goal_f = None
    exhausted = False
    q_to = np.empty(n, np.int32)
    iters = 0

    def rewire(src, dst):
        """LaCAM*: add edge src -> dst and propagate cheaper g-values (Dijkstra-like sweep)."""
        nonlocal goal_f
        src.neighbors.add(dst)
        queue = deque([src])
        while queue:
            a = queue.popleft()
            for b in a.neighbors:
                gv = a.g + edge_cost(a.q, b.q)
                if gv < b.g:
                    b.g = gv
                    b.parent = a
                    queue.append(b)
                    if goal_node is not None and b is goal_node:
                        goal_f = gv
                    if goal_f is not None and gv + b.h < goal_f:
                        open_stack.append(b)

    while True:
        if not open_stack:
            exhausted = True
            break
        iters += 1
        if (iters & 63) == 0 and time.perf_counter() > deadline:
            break
        node = open_stack[-1]
        if goal_node is None and node.h == 0:  # every agent on its goal
            goal_node = node
            goal_f = node.g
            if not lacam_star:
                break
        if goal_f is not None and node.g + node.h >= goal_f:
            open_stack.pop()
            continue
        if not node.tree:
            open_stack.pop()
            continue
        low = node.tree.popleft()
        depth = low[3]
        if depth < n:
            a = int(node.order[depth])
            c = nbr_lists[node.q[a]] + [int(node.q[a])]
            rng.shuffle(c)
            for u in c:
                node.tree.append((low, a, u, depth + 1))
        # materialise the constraint set of this low-level node
        k = 0
        x = low
        while x[3] > 0:
            who[k] = x[1]
            where[k] = x[2]
            k += 1
            x = x[0]
        if not work.step(node.q, q_to, node.order, who, where, k):
            continue
        key = q_to.tobytes()
        known = explored.get(key)
        if known is not None:
            if lacam_star:
                rewire(node, known)
            if rng.random() < restart_prob:
                open_stack.append(root)
            else:
                open_stack.append(known)
            continue
        q_new = q_to.copy()
        on_goal = q_new == g_v
        prio = np.where(on_goal, node.prio - np.floor(node.prio), node.prio + 1.0)
        child = _HNode(q_new, node, node.g + edge_cost(node.q, q_new), h_of(q_new), prio)
        node.neighbors.add(child)
        explored[key] = child
        open_stack.append(child)

    if goal_node is None:
        return None, len(explored), exhausted
    seq = []
    x = goal_node
    while x is not None:
        seq.append(x.q)
        x = x.parent
    seq.reverse()
    return np.stack(seq).astype(np.int32), len(explored), exhausted  # (T + 1, N) vertex ids


def solve(
    obstacles,
    starts,
    goals,
    *,
    time_limit: float = 10.0,
    seed: int = 0,
    refine: bool = False,
    refine_time: float | None = None,
    refine_iters: int | None = None,
    portfolio: int = 4,
    lacam_star: bool = False,
    use_swap: bool = True,
    restart_prob: float = 0.001,
) -> Solution:
    """Solve one MAPF instance (4-connected grid, vertex + swap conflicts forbidden, agents stay).

    Args:
      obstacles: (H, W) bool, True = obstacle.
      starts: (N, 2) int (row, col), distinct free cells.
      goals: (N, 2) int (row, col), distinct free cells.
      time_limit: seconds of wall-clock time for the whole call.
      seed: seeds PIBT's tie-breaking and the low-level candidate order; same seed, same plan.
      refine: after the first plan, improve its sum of costs by large neighbourhood search
        (``steam_jax.experts.refine``) for ``refine_time`` seconds (default: until ``time_limit``),
        stopping early if every agent is on a shortest path. Without it the first plan is returned.
      refine_time: refinement budget in seconds (capped by what is left of ``time_limit``).
      refine_iters: optional cap on LNS iterations. A time budget makes the refined plan depend on
        the machine's speed; with ``refine_iters`` (and enough time) the plan depends on ``seed`` only.
      portfolio: with ``refine``, number of extra LaCAM runs (seeds derived from ``seed``, each
        capped at 5% of the refinement budget) whose cheapest plan seeds the LNS.
      lacam_star: LaCAM*: keep searching after the first plan (rewiring, pruning by f) until
        ``time_limit`` or until the search space is exhausted (``Solution.optimal``). Runs before the
        LNS refinement; it is much slower per unit of improvement, so it is off by default.
      use_swap: PIBT swap operation (Engineering LaCAM*); leave on except for ablations.
      restart_prob: probability that revisiting a known configuration puts the start node back on
        top of the open stack (random restart from Engineering LaCAM*; helps escape dead regions).
    Returns:
      :class:`Solution`.
    Raises:
      ValueError: malformed input (shapes, cells off the grid or on obstacles, duplicate cells).
      NoSolutionError: some goal is unreachable, the search space was exhausted (no solution), or no
        plan was found within ``time_limit``.
    """
    t0 = time.perf_counter()
    obstacles, starts, goals = _check_inputs(obstacles, starts, goals, time_limit)
    deadline = t0 + float(time_limit)
    n = starts.shape[0]
    cell_id, cells, nbr, deg = build_graph(obstacles)
    s_v = cell_id[starts[:, 0], starts[:, 1]].astype(np.int32)
    g_v = cell_id[goals[:, 0], goals[:, 1]].astype(np.int32)
    dist = distance_tables(nbr, g_v)
    ar = np.arange(n)
    d0 = dist[ar, s_v]
    if (d0 >= UNREACHED).any():
        k = int(np.argmax(d0 >= UNREACHED))
        raise NoSolutionError(
            f"no solution: agent {k}'s goal {tuple(goals[k].tolist())} is unreachable from its start {tuple(starts[k].tolist())}",
            "unreachable",
        )
    lower_bound = int(d0.sum())

    vpaths, n_explored, exhausted = _lacam_search(
        s_v, g_v, nbr, deg, dist, seed=seed, deadline=deadline, use_swap=use_swap,
        restart_prob=restart_prob, lacam_star=lacam_star,
    )
    runtime = time.perf_counter() - t0
    if vpaths is None:
        if exhausted:
            raise NoSolutionError(
                f"no solution: search space exhausted after {n_explored} configurations "
                f"({runtime:.2f} s); the instance is unsolvable",
                "exhausted",
                n_explored,
            )
        raise NoSolutionError(
            f"no solution within {time_limit:g} s ({n_explored} configurations explored, seed {seed})",
            "timeout",
            n_explored,
        )
    n_refine = 0
    if refine:
        t_now = time.perf_counter()
        stop = deadline if refine_time is None else min(deadline, t_now + float(refine_time))
        # portfolio: a few more LaCAM runs with other seeds, each capped at a small share of the
        # budget; LNS then starts from the cheapest plan (it is local, so the start matters)
        best = _soc_v(vpaths, g_v)
        for j in range(1, portfolio + 1):
            share = min(stop, time.perf_counter() + 0.05 * (stop - t_now))
            vp, _, _ = _lacam_search(
                s_v, g_v, nbr, deg, dist, seed=seed + 7919 * j, deadline=share, use_swap=use_swap,
                restart_prob=restart_prob, lacam_star=False,
            )
            if vp is not None and _soc_v(vp, g_v) < best:
                vpaths, best = vp, _soc_v(vp, g_v)
        vpaths, n_refine = refine_plan(vpaths, s_v, g_v, nbr, deg, dist, deadline=stop, seed=seed,
                                       max_iters=refine_iters)
    # the goal configuration may recur earlier after refinement: the plan is over the first time
    at_goal = np.all(vpaths == g_v[None], axis=1)
    vpaths = vpaths[: int(np.argmax(at_goal)) + 1]
    paths = cells[vpaths].astype(np.int32)
    soc, makespan = plan_costs(paths, goals)
    return Solution(
        paths=paths,
        solved=True,
        soc=soc,
        makespan=makespan,
        runtime=time.perf_counter() - t0,
        nodes=n_explored,
        lower_bound=lower_bound,
        optimal=bool(lacam_star and exhausted),
        refine_iterations=n_refine,
    )


def _soc_v(vpaths, g_v) -> int:
    off = vpaths != g_v[None]
    t1 = off.shape[0]
    last = np.where(off.any(0), t1 - 1 - np.argmax(off[::-1], 0), -1)
    return int((last + 1).sum())


def plan_costs(paths: np.ndarray, goals: np.ndarray) -> tuple[int, int]:
    """(sum of costs, makespan) of a plan: arrival = 1 + last step an agent is off its goal.

    Args:
      paths: (T + 1, N, 2) int (row, col).
      goals: (N, 2) int.
    """
    off = np.any(paths != goals[None], axis=-1)  # (T + 1, N)
    t1 = off.shape[0]
    last_off = np.where(off.any(axis=0), t1 - 1 - np.argmax(off[::-1], axis=0), -1)
    arrival = last_off + 1
    return int(arrival.sum()), int(arrival.max(initial=0))
