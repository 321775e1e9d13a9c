"""CS-PIBT: a one-step collision shield built from PIBT, as a pure, jittable JAX function.

Collision-Shielding PIBT (Veerapaneni et al., ICAPS 2024, "Improving Learnt Local MAPF Policies with
Heuristic Search"; "Work Smarter Not Harder", ICRA 2025) runs one step of PIBT (Okumura et al.,
"Priority Inheritance with Backtracking", 2019/2022) in which each agent's preference order over its
5 actions comes from the learnt policy's action probabilities instead of its distance to goal.

PIBT, one step (``funcPIBT(i, parent)``, written out in the docstring of :func:`cs_pibt_step`):
agents are visited in decreasing priority; an agent takes the first action in its preference order
whose cell is free of obstacles, not reserved for the next step, and not a swap with the agent that
pushed it. Entering a cell whose occupant has not planned yet *pushes* the occupant, which inherits
the priority and must move out (it may not wait, its cell is reserved). If the occupant cannot move,
the pusher backtracks to its next choice; an agent with no choice left waits.

Recursion is emulated with an explicit stack inside one bounded ``lax.while_loop``. Every loop
iteration is one *attempt* by one agent (the agent on top of the stack, or the next unplanned agent
in priority order when the stack is empty) and ends in exactly one of: push a child, fail (wait and
pop), succeed (the whole stack succeeds, since in PIBT a parent returns ``True`` as soon as its child
does). Each agent is called at most once and fails at most once, so there are ``N + (failed calls)
<= 2 N`` iterations per step: the sequential depth is linear in the number of agents, and each
iteration does O(N + 5) vectorised work (root search, one-hot updates of per-agent arrays) plus O(1)
scatters into the (H*W,) reservation table, O(N^2) elementwise in all.

Collision systems. The output is free of vertex and edge-swap conflicts. How an agent may *follow*
(enter a cell being vacated in the same step) depends on the environment's rules, so it is a static
option matching ``EnvConfig.collision_system``:

* ``'soft'``: following in any order is legal (POGEMA's soft rule, MAPF-GPT's evaluation setting).
* ``'priority'``: POGEMA moves agents sequentially by index, so agent i may enter the cell of agent j
  only if ``j < i`` (j moves first). Entering (or pushing) a higher-index occupant is not a candidate.
* ``'block_both'``: POGEMA blocks any move into a currently occupied cell, so cells occupied by an
  active agent are never candidates (no pushes happen; PIBT reduces to prioritised choice).

Rotations (cycles of length >= 3 where every agent enters the next one's cell) are legal only under
``'soft'``. Plain PIBT produces them (an agent deep in a push chain may enter the cell its root
vacates). With ``allow_rotations=False`` (the default) a candidate whose occupant is on the current
push stack is skipped, which is exactly the condition that closes a cycle; the output is then a set
of chains ending in free cells, valid under soft rules and never needing a rotation.
``allow_rotations=True`` (soft only) reproduces PIBT's behaviour exactly.

Preference orders (``ordering``, static):

* ``'probs'``: all actions by decreasing probability (the deterministic mode of the public code).
* ``'action'``: ``first_actions`` (the action the runner already selected, by argmax or by sampling)
  first, then the rest by decreasing probability. With sampled first actions this is the variant
  "sample the first choice, order the rest by probability" (the sampled CS-PIBT of Veerapaneni et
  al. 2024); with argmax it equals ``'probs'``.
* ``'sample'``: as ``'action'`` but the first action is sampled here from the probabilities with
  ``key``.
* ``'gumbel'``: a full random order drawn without replacement in proportion to the probabilities
  (Plackett-Luce via Gumbel top-k), the "probabilistic" mode of the public CS-PIBT code (as
  vendored in MAPF-GPT-DDG, ``gpt/cs_pibt.py``).

Probabilities are restricted to moves that stay on the map and off obstacles and renormalised
(uniform over those moves when they hold no mass). Ties in the primary key go to the move that ends
closer to the goal (Manhattan distance, PIBT's distance heuristic), then to a seeded random key.

Bad input: a row of ``probs`` that is not a distribution (a NaN or inf, a negative entry, or an
all-zero row) makes that agent *fall back*: wait is its first choice, then the other moves by the
tie-break above (so a pusher can still move it out of the way, which keeps the output conflict-free).
Fallbacks are reported in :class:`ShieldInfo` and counted by the action filter. On the host use
:func:`check_probabilities` to reject such input with a message before anything is jitted.

Shapes are for one episode; vmap for batches.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax

from steam_jax.shields.base import ActionFilter
from steam_jax.types import MOVES, NUM_ACTIONS, Array, PRNGKey

COLLISION_SYSTEMS = ("soft", "priority", "block_both")
ORDERINGS = ("action", "probs", "sample", "gumbel")

_NIL = -1  # no agent / not planned yet
_IDLE = -2  # q_to of an inactive agent: never planned, never pushed, occupies nothing


@struct.dataclass
class ShieldInfo:
    """Diagnostics of one shield step.

    Attributes:
      fallback: (N,) bool, the agent's probabilities were not a distribution (it got wait-first).
      iterations: () int32, while-loop iterations used (at most ``2 N``).
      complete: () bool, every active agent was planned within the bound (always True; a False here
        would be a bug, and unplanned agents are then made to wait).
    """

    fallback: Array
    iterations: Array
    complete: Array


def check_probabilities(probs, atol: float = 1e-3) -> np.ndarray:
    """Host-side validation of per-agent action probabilities.

    Args:
      probs: array-like (N, 5) (or (..., N, 5)), one distribution over actions per agent.
      atol: allowed deviation of each row sum from 1.
    Returns:
      The probabilities as a float32 numpy array.
    Raises:
      ValueError naming the first offending agent if a row has a NaN/inf, a negative entry, or does
      not sum to 1 (an all-zero row included).
    """
    p = np.asarray(probs, dtype=np.float64)
    if p.ndim < 2 or p.shape[-1] != NUM_ACTIONS:
        raise ValueError(f"probabilities must have shape (N, {NUM_ACTIONS}), got {p.shape}")
    rows = p.reshape(-1, NUM_ACTIONS)
    bad = ~np.isfinite(rows).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"probabilities of agent {i} are not finite: {rows[i].tolist()}")
    neg = (rows < 0).any(axis=1)
    if neg.any():
        i = int(np.flatnonzero(neg)[0])
        raise ValueError(f"probabilities of agent {i} have a negative entry: {rows[i].tolist()}")
    sums = rows.sum(axis=1)
    off = np.abs(sums - 1.0) > atol
    if off.any():
        i = int(np.flatnonzero(off)[0])
        what = "are all zero" if sums[i] == 0 else f"sum to {sums[i]:.6g}, not 1"
        raise ValueError(f"probabilities of agent {i} {what}: {rows[i].tolist()}")
    return p.astype(np.float32)


def check_config(collision_system: str, ordering: str, allow_rotations: bool) -> None:
    """Validate the static options (raises ValueError)."""
    if collision_system not in COLLISION_SYSTEMS:
        raise ValueError(f"unknown collision_system {collision_system!r}; expected one of {COLLISION_SYSTEMS}")
    if ordering not in ORDERINGS:
        raise ValueError(f"unknown ordering {ordering!r}; expected one of {ORDERINGS}")
    if allow_rotations and collision_system != "soft":
        raise ValueError(
            f"allow_rotations=True is only legal under collision_system='soft' (POGEMA blocks rotations "
            f"under {collision_system!r})"
        )


def candidate_cells(obstacles: Array, positions: Array) -> tuple[Array, Array]:
    """Cells of the 5 actions and whether they can be entered.

    Returns:
      cells (N, 5, 2) int32 (clipped to the map; meaningless where not valid), valid (N, 5) bool:
      the move stays on the map and off obstacles (wait is always valid).
    """
    h, w = obstacles.shape
    cand = positions[:, None, :] + MOVES[None, :, :]
    inside = (cand[..., 0] >= 0) & (cand[..., 0] < h) & (cand[..., 1] >= 0) & (cand[..., 1] < w)
    cand = jnp.clip(cand, 0, jnp.array([h - 1, w - 1], jnp.int32))
    valid = inside & ~obstacles[cand[..., 0], cand[..., 1]]
    valid = valid.at[:, 0].set(True)
    return cand.astype(jnp.int32), valid


def invalid_distribution(probs: Array) -> Array:
    """(N,) bool: the row is not a distribution (non-finite, negative entry, or no positive mass)."""
    finite = jnp.all(jnp.isfinite(probs), axis=-1)
    nonneg = jnp.all(probs >= 0, axis=-1)
    mass = jnp.sum(jnp.where(jnp.isfinite(probs), probs, 0.0), axis=-1) > 0
    return ~(finite & nonneg & mass)


def preference_orders(
    probs: Array,
    valid: Array,
    cells: Array,
    goals: Array,
    noise: Array,
    ordering: str = "probs",
    first_actions: Array | None = None,
) -> tuple[Array, Array]:
    """Each agent's order over its 5 actions (see the module docstring).

    Args:
      probs: (N, 5) float32 action probabilities.
      valid: (N, 5) bool from :func:`candidate_cells`.
      cells: (N, 5, 2) int32 from :func:`candidate_cells`.
      goals: (N, 2) int32, for the Manhattan tie-break.
      noise: (N, 10) float32 uniform [0, 1) draws: [:, :5] break ties, [:, 5:] drive 'sample' and
        'gumbel' (one draw per step keeps the compiled program small).
      ordering: one of ``ORDERINGS`` (static).
      first_actions: (N,) int32, required for 'action'; values outside 0..4 mean "no first choice".
    Returns:
      order (N, 5) int32 action ids, most preferred first; fallback (N,) bool.
    """
    fallback = invalid_distribution(probs)
    p = jnp.where(valid & ~fallback[:, None], probs, 0.0).astype(jnp.float32)
    mass = jnp.sum(p, axis=-1, keepdims=True)
    uniform = valid.astype(jnp.float32) / jnp.sum(valid, axis=-1, keepdims=True)
    p = jnp.where(mass > 0, p / jnp.where(mass > 0, mass, 1.0), uniform)

    actions = jnp.arange(NUM_ACTIONS, dtype=jnp.int32)
    tiny = jnp.finfo(jnp.float32).tiny
    gumbel = -jnp.log(-jnp.log(jnp.clip(noise[:, NUM_ACTIONS:], tiny, 1.0 - 1e-7)))
    log_p = jnp.where(p > 0, jnp.log(jnp.where(p > 0, p, 1.0)), -jnp.inf)
    if ordering == "probs":
        primary = p
    elif ordering in ("action", "sample"):
        if ordering == "action":
            if first_actions is None:
                raise ValueError("ordering='action' needs first_actions")
            first = first_actions.astype(jnp.int32)
        else:
            first = jnp.argmax(log_p + gumbel, axis=-1).astype(jnp.int32)  # Gumbel-max = a categorical draw
        # 2 > any probability: the first choice leads, the rest keep their probability order.
        primary = p + 2.0 * (actions[None, :] == first[:, None])
    elif ordering == "gumbel":
        primary = log_p + gumbel  # Gumbel top-k = Plackett-Luce order without replacement
    else:
        raise ValueError(f"unknown ordering {ordering!r}; expected one of {ORDERINGS}")
    primary = jnp.where(fallback[:, None], (actions == 0).astype(primary.dtype)[None, :], primary)

    manhattan = jnp.sum(jnp.abs(cells - goals[:, None, :]), axis=-1).astype(jnp.float32)
    tie = noise[:, :NUM_ACTIONS]
    # lexsort: last key is primary, ascending -> negate for "largest first".
    order = jnp.lexsort((-tie, manhattan, -primary), axis=-1).astype(jnp.int32)
    return order, fallback


@struct.dataclass
class _PIBTCarry:
    """The state of :func:`_pibt`'s loop (agents by label, cells by flat id; field order = leaf order).

    Attributes:
      occ_nxt: (H*W,) int32, label that reserved the cell for the next step (-1 none).
      q_to: (N,) int32, the agent's reserved next cell (-1 not planned yet, -2 inactive).
      ptr: (N,) int32, next preference index to try.
      stack: (N,) int32, labels on the emulated ``funcPIBT`` recursion stack.
      on_stack: (N,) bool.
      sp: () int32, stack size.
      iterations: () int32, loop iterations so far.
    """

    occ_nxt: Array
    q_to: Array
    ptr: Array
    stack: Array
    on_stack: Array
    sp: Array
    iterations: Array


def _pibt(
    order: Array,
    pref_cells: Array,
    pref_ok: Array,
    from_cell: Array,
    active: Array,
    num_cells: int,
    collision_system: str,
    allow_rotations: bool,
):
    """The PIBT loop over flat cell ids.

    Agents are relabelled by planning order (label r = r-th in ``order``), so the next root is simply
    the first unplanned label, and per-agent arrays are updated with one-hot selects (cheap under
    vmap) rather than scatters; only the (H*W,) reservation table is scattered into.

    Returns (next cell (N,) int32 per original agent, -1 if unplanned; iterations (); complete ()).
    """
    n = order.shape[0]
    labels = jnp.arange(n, dtype=jnp.int32)
    pc, pok, fc, act_r = pref_cells[order], pref_ok[order], from_cell[order], active[order]
    occ_now = jnp.full((num_cells,), _NIL, jnp.int32)
    occ_now = occ_now.at[jnp.where(act_r, fc, num_cells)].set(labels, mode="drop")
    k5 = jnp.arange(NUM_ACTIONS, dtype=jnp.int32)

    init = _PIBTCarry(
        occ_nxt=jnp.full((num_cells,), _NIL, jnp.int32),
        q_to=jnp.where(act_r, _NIL, _IDLE).astype(jnp.int32),
        ptr=jnp.zeros((n,), jnp.int32),
        stack=jnp.zeros((n,), jnp.int32),
        on_stack=jnp.zeros((n,), bool),
        sp=jnp.int32(0),
        iterations=jnp.int32(0),
    )
    max_iters = 2 * n

    def cond(c):
        return ((c.sp > 0) | jnp.any(c.q_to == _NIL)) & (c.iterations < max_iters)

    def body(c):
        occ_nxt, q_to, ptr, stack, on_stack, sp, it = (c.occ_nxt, c.q_to, c.ptr, c.stack, c.on_stack, c.sp,
                                                       c.iterations)

        # Stack empty: the first unplanned agent in priority order becomes a root.
        need_root = sp == 0
        i = jnp.where(need_root, jnp.argmax(q_to == _NIL), stack[jnp.maximum(sp - 1, 0)])
        stack = jnp.where(need_root & (labels == 0), i, stack)
        sp = jnp.where(need_root, 1, sp)
        is_i = labels == i
        on_stack = on_stack | is_i

        # All candidates from ptr[i] on, checked at once.
        cells = pc[i]
        j = occ_now[cells]
        has_j = (j != _NIL) & (j != i)
        jj = jnp.maximum(j, 0)
        ok = pok[i] & (k5 >= ptr[i]) & (occ_nxt[cells] == _NIL)  # vertex conflict
        ok &= ~(has_j & (q_to[jj] == fc[i]))  # edge swap with the agent there
        if not allow_rotations:
            ok &= ~(has_j & on_stack[jj])  # entering an ancestor's cell would close a cycle
        if collision_system == "priority":
            ok &= ~has_j | (order[jj] < order[i])  # POGEMA moves lower (original) indices first
        elif collision_system == "block_both":
            ok &= ~has_j  # POGEMA blocks any move into an occupied cell

        found = jnp.any(ok)
        kk = jnp.argmax(ok)
        v = jnp.where(found, cells[kk], fc[i])
        jv = jj[kk]
        push = found & has_j[kk] & (q_to[jv] == _NIL)
        success = found & ~push

        # Reserve the chosen cell, or wait in place on failure (PIBT overwrites the parent's
        # reservation of this cell, which the parent then gives up).
        occ_nxt = occ_nxt.at[v].set(i)
        q_to = jnp.where(is_i, v, q_to)
        ptr = jnp.where(is_i, jnp.where(found, kk + 1, NUM_ACTIONS), ptr)
        stack = jnp.where(push & (labels == sp), jv, stack)
        on_stack = jnp.where(push & (labels == jv), True, on_stack)
        on_stack = on_stack & ~(is_i & ~found) & ~success
        sp = jnp.where(push, sp + 1, jnp.where(success, 0, sp - 1))
        return _PIBTCarry(occ_nxt=occ_nxt, q_to=q_to, ptr=ptr, stack=stack, on_stack=on_stack, sp=sp,
                          iterations=it + 1)

    out = lax.while_loop(cond, body, init)
    q_to, iters = out.q_to, out.iterations
    nxt = jnp.zeros((n,), jnp.int32).at[order].set(q_to)
    unplanned = nxt == _NIL
    return nxt, iters, ~jnp.any(unplanned)


def cs_pibt_step(
    positions: Array,
    goals: Array,
    probs: Array,
    priorities: Array,
    obstacles: Array,
    key: PRNGKey,
    *,
    active: Array | None = None,
    first_actions: Array | None = None,
    collision_system: str = "soft",
    ordering: str = "probs",
    allow_rotations: bool = False,
) -> tuple[Array, ShieldInfo]:
    """One step of CS-PIBT: collision-free actions from action probabilities.

    Pseudocode of what the while loop computes (PIBT, Okumura et al.; CS-PIBT preference orders)::

        for i in agents by decreasing priority (ties: seeded random):
            if i not planned: funcPIBT(i, parent=None)
        funcPIBT(i, parent):
            for a in pref[i]:                       # from the policy's probabilities
                v = cell(i, a)
                if v off-map/obstacle or reserved[v]: continue
                j = occupant_now[v]
                if j is not None and j != i and next[j] == cur[i]: continue      # swap
                if rule forbids following j (collision system / rotation): continue
                next[i] = v; reserved[v] = i
                if j is not None and j != i and j not planned and not funcPIBT(j, i): continue
                return True
            next[i] = cur[i]; reserved[cur[i]] = i; return False

    Args:
      positions: (N, 2) int32 current cells (row, col).
      goals: (N, 2) int32 (only for the Manhattan tie-break among equally likely moves).
      probs: (N, 5) float32 action probabilities (rows that are not distributions fall back to wait).
      priorities: (N,) float, larger = planned earlier; ties broken by ``key``.
      obstacles: (H, W) bool.
      key: jax.random key.
      active: (N,) bool or None (all active). Inactive agents occupy nothing and get action 0.
      first_actions: (N,) int32, the first choice for ``ordering='action'``.
      collision_system: 'soft' | 'priority' | 'block_both' (static), the env's rule.
      ordering: 'action' | 'probs' | 'sample' | 'gumbel' (static).
      allow_rotations: static; soft only.
    Returns:
      actions (N,) int32 in 0..4, and a :class:`ShieldInfo`.
    """
    check_config(collision_system, ordering, allow_rotations)
    n = positions.shape[0]
    h, w = obstacles.shape
    positions = positions.astype(jnp.int32)
    if active is None:
        active = jnp.ones((n,), bool)
    noise = jax.random.uniform(key, (n, 1 + 2 * NUM_ACTIONS))

    cells, valid = candidate_cells(obstacles, positions)
    pref, fallback = preference_orders(probs, valid, cells, goals, noise[:, 1:], ordering, first_actions)
    flat = cells[..., 0] * w + cells[..., 1]
    pref_cells = jnp.take_along_axis(flat, pref, axis=1)
    pref_ok = jnp.take_along_axis(valid, pref, axis=1)
    from_cell = positions[:, 0] * w + positions[:, 1]

    agent_order = jnp.lexsort((-noise[:, 0], -priorities.astype(jnp.float32))).astype(jnp.int32)

    nxt, iters, complete = _pibt(agent_order, pref_cells, pref_ok, from_cell, active, h * w,
                                 collision_system, allow_rotations)
    # the action whose (valid) cell was reserved; valid cells of one agent are distinct
    hit = valid & (flat == nxt[:, None])
    act = jnp.where(active & jnp.any(hit, axis=-1), jnp.argmax(hit, axis=-1), 0).astype(jnp.int32)
    return act, ShieldInfo(fallback=fallback & active, iterations=iters, complete=complete)


# ----------------------------------------------------------------------------------------------------
# Action filter


PRIORITY_MODES = ("pibt", "distance")


@struct.dataclass
class CSPIBTState:
    """Per-episode memory of the CS-PIBT filter.

    Attributes:
      eta: (N,) int32, steps since the agent was last on its goal (PIBT's elapsed-time priority).
      prev_goals: (N, 2) int32, goals at the previous step (a change means the agent arrived, in
        lifelong/restart mode, and resets ``eta``).
      num_fallbacks: () int32, active agent-steps whose probabilities were not a distribution.
      num_overrides: () int32, active agent-steps where the shield changed the incoming action.
      last_iterations: () int32, while-loop iterations of the last step.
    """

    eta: Array
    prev_goals: Array
    num_fallbacks: Array
    num_overrides: Array
    last_iterations: Array


def agent_priorities(eta: Array, dist: Array, priority: str = "pibt") -> Array:
    """Lexicographic PIBT priorities as one float per agent (larger = planned earlier).

    ``'pibt'``: longer since last on goal first, then further from goal.
    ``'distance'``: further from goal first, then longer since last on goal.
    ``dist`` is the cost-to-go at the agent's cell (non-finite counts as 0). Exact ties keep equal
    values; :func:`cs_pibt_step` breaks them with its seeded key.
    Returns (N,) float32 dense ranks (0 = lowest priority).
    """
    n = eta.shape[0]
    dist = jnp.where(jnp.isfinite(dist), dist, 0.0).astype(jnp.float32)
    eta = eta.astype(jnp.float32)
    if priority == "pibt":
        major, minor = eta, dist
    elif priority == "distance":
        major, minor = dist, eta
    else:
        raise ValueError(f"unknown priority {priority!r}; expected one of {PRIORITY_MODES}")
    order = jnp.lexsort((minor, major))  # ascending
    a, b = major[order], minor[order]
    new_group = jnp.concatenate([jnp.zeros((1,), bool), (a[1:] != a[:-1]) | (b[1:] != b[:-1])])
    rank = jnp.cumsum(new_group).astype(jnp.float32)
    return jnp.zeros((n,), jnp.float32).at[order].set(rank)


def make_cs_pibt(
    collision_system: str = "soft",
    ordering: str = "action",
    priority: str = "pibt",
    allow_rotations: bool = False,
    temperature: float = 1.0,
):
    """CS-PIBT as an :class:`~steam_jax.shields.base.ActionFilter`.

    The probabilities are ``softmax(logits / temperature)`` (``params = {'temperature': ...}``, traced).
    Priorities come from ``obs.fields`` (cost-to-go at each agent's cell) and the filter's ``eta``
    counter (see :func:`agent_priorities`). Options are static; see the module docstring.

    Args:
      collision_system: the env's ``EnvConfig.collision_system``.
      ordering: 'action' (default: the selected action first, the rest by probability), 'probs',
        'sample' or 'gumbel'.
      priority: 'pibt' (default) or 'distance'.
      allow_rotations: soft only.
      temperature: softmax temperature for the probabilities.
    """
    check_config(collision_system, ordering, allow_rotations)
    if priority not in PRIORITY_MODES:
        raise ValueError(f"unknown priority {priority!r}; expected one of {PRIORITY_MODES}")
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")

    def init(fparams, obs, key):
        del fparams, key
        n = obs.positions.shape[0]
        return CSPIBTState(
            eta=jnp.zeros((n,), jnp.int32),
            prev_goals=obs.goals.astype(jnp.int32),
            num_fallbacks=jnp.int32(0),
            num_overrides=jnp.int32(0),
            last_iterations=jnp.int32(0),
        )

    def apply(fparams, fstate, obs, logits, actions, key):
        on_goal = jnp.all(obs.positions == obs.goals, axis=-1)
        arrived = on_goal | jnp.any(obs.goals != fstate.prev_goals, axis=-1)
        eta = jnp.where(arrived, 0, fstate.eta + 1).astype(jnp.int32)
        n = obs.positions.shape[0]
        dist = obs.fields[jnp.arange(n), obs.positions[:, 0], obs.positions[:, 1]]
        prio = agent_priorities(eta, dist, priority)
        probs = jax.nn.softmax(logits.astype(jnp.float32) / fparams["temperature"], axis=-1)
        out, info = cs_pibt_step(
            obs.positions, obs.goals, probs, prio, obs.obstacles, key,
            active=obs.active, first_actions=actions, collision_system=collision_system,
            ordering=ordering, allow_rotations=allow_rotations,
        )
        new = CSPIBTState(
            eta=eta,
            prev_goals=obs.goals.astype(jnp.int32),
            num_fallbacks=fstate.num_fallbacks + jnp.sum(info.fallback).astype(jnp.int32),
            num_overrides=fstate.num_overrides + jnp.sum(obs.active & (out != actions)).astype(jnp.int32),
            last_iterations=info.iterations,
        )
        return out, new

    name = f"cs-pibt[{collision_system},{ordering},{priority}{',rot' if allow_rotations else ''}]"
    return ActionFilter(init=init, apply=apply, params={"temperature": jnp.float32(temperature)}, name=name)
