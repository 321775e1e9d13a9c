"""DDG failure detection: the first point in a recorded episode from which the policy made no progress.

* a **deadlocked pair**: two adjacent agents, both off their goals, neither moving for ``window``
  steps, each one's cost-to-go lower in the other's cell (each blocks the other's shortest path);
* a **stall**: an agent off its goal whose cost-to-go at ``t + window`` is not below its value at ``t``;
* an **unsolved episode** with neither: the step where the summed cost-to-go was lowest (the closest
  the policy came to the goal configuration).

The failure point is the window's *start* ``t``; the earliest one per episode counts. Used by PRIMAL2's
recovery data (``primal2_recovery``) and by MAPF-GPT's fine-tuning rounds with ``detector='progress'``.

MAPF-GPT-DDG's own rule (``detector='gap'``, :func:`worst_window`) compares the policy with the expert
instead: the expert plans from the recorded state every ``window`` steps, and the failure point is the
start of the window over which the policy's cost grew most against the expert's.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

KINDS = ("none", "deadlock", "stall", "unsolved", "degraded")


def _detect_one(obstacles, positions, goals, steps, window: int):
    from steam_jax import cost2go

    k = window
    fields = cost2go.distance_fields(obstacles, goals)  # (N, H, W), +inf on obstacles
    t1, n, _ = positions.shape
    ag = jnp.arange(n)
    d = fields[ag[None, :], positions[..., 0], positions[..., 1]]  # (T+1, N) cost-to-go along the episode
    nw = t1 - k  # window starts 0 .. T - k
    valid = jnp.arange(nw) + k <= steps  # the window ends inside the episode
    d0, d1 = d[:nw], d[k:]
    stall = valid[:, None] & (d1 >= d0) & (d1 > 0)
    moved = jnp.any(positions[1:] != positions[:-1], axis=-1)  # (T, N)
    cm = jnp.concatenate([jnp.zeros((1, n), jnp.int32), jnp.cumsum(moved.astype(jnp.int32), axis=0)])
    still = (cm[k:] - cm[:nw]) == 0  # no move in [t, t + k]
    p0 = positions[:nw]
    adj = (jnp.abs(p0[:, :, None, 0] - p0[:, None, :, 0]) + jnp.abs(p0[:, :, None, 1] - p0[:, None, :, 1])) == 1
    into = fields[ag[None, :, None], p0[:, None, :, 0], p0[:, None, :, 1]] < d0[:, :, None]  # [t, i, j]
    stuck = still & (d0 > 0)
    dl = valid[:, None, None] & adj & into & jnp.swapaxes(into, 1, 2) & stuck[:, :, None] & stuck[:, None, :]
    any_dl = dl.any(axis=(1, 2))
    any_st = stall.any(axis=1)
    hit = any_dl | any_st
    found = hit.any()
    t_hit = jnp.argmax(hit)
    solved = jnp.all(d[steps] == 0)
    total = jnp.where(jnp.arange(t1) <= steps, d.sum(axis=1), jnp.inf)
    t_best = jnp.argmin(total)  # first step with the lowest summed cost-to-go
    t = jnp.where(found, t_hit, jnp.where(solved, -1, t_best)).astype(jnp.int32)
    kind = jnp.where(found, jnp.where(any_dl[t_hit], 1, 2), jnp.where(solved, 0, 3)).astype(jnp.int32)
    dl_t = jnp.triu(dl[t_hit], 1)
    flat = jnp.argmax(dl_t.reshape(-1))
    pair = jnp.where(any_dl[t_hit] & found, jnp.stack([flat // n, flat % n]), -1).astype(jnp.int32)
    agents = jnp.where(kind == 1, dl[t_hit].any(axis=1), jnp.where(kind == 2, stall[t_hit], d[t_best] > 0))
    return {"t": t, "kind": kind, "pair": pair, "agents": agents & (kind > 0), "solved": solved}


@functools.partial(jax.jit, static_argnames=("window",))
def _detect_batch(obstacles, positions, goals, steps, window):
    from jax import lax

    return lax.map(lambda xs: _detect_one(*xs, window), (obstacles, positions, goals, steps))


def detect_failures(obstacles, positions, goals, steps, *, window: int) -> dict:
    """First failure point of every episode (one jitted call; ``lax.map`` over episodes bounds memory).

    Args:
      obstacles: (B, H, W) bool (padding with obstacles is fine); positions: (B, T + 1, N, 2) recorded
        trajectories (rows after an episode's end repeat its final positions); goals: (B, N, 2);
      steps: (B,) steps each episode ran; window: k (static).
    Returns:
      numpy dict: ``t`` (B,) failure step (-1: none), ``kind`` (B,) index into ``KINDS``
      (0 none, 1 deadlock, 2 stall, 3 unsolved), ``pair`` (B, 2) the first deadlocked pair (i < j; -1),
      ``agents`` (B, N) agents involved at ``t``, ``solved`` (B,).
    """
    positions = np.asarray(positions, np.int32)
    if positions.ndim != 4 or positions.shape[-1] != 2:
        raise ValueError(f"positions must be (B, T + 1, N, 2), got {positions.shape}")
    if not 1 <= window < positions.shape[1]:
        raise ValueError(f"window={window} must be in 1..T (T = {positions.shape[1] - 1})")
    out = _detect_batch(jnp.asarray(obstacles, bool), jnp.asarray(positions), jnp.asarray(goals, jnp.int32),
                        jnp.asarray(steps, jnp.int32), window=int(window))
    return {k: np.asarray(v) for k, v in out.items()}


def detect_by_agents(obstacles, positions: list, goals: list, steps, *, window: int) -> dict:
    """:func:`detect_failures` over episodes of mixed agent counts (a round cycles through several):
    one call per agent count, results put back in episode order (``agents`` / ``pair`` as lists)."""
    groups: dict[int, list[int]] = {}
    for i, g in enumerate(goals):
        groups.setdefault(int(np.shape(g)[0]), []).append(i)
    b = len(goals)
    out = {"t": np.zeros(b, np.int32), "kind": np.zeros(b, np.int32), "solved": np.zeros(b, bool),
           "pair": [None] * b, "agents": [None] * b}
    steps = np.asarray(steps)
    for _, idx in sorted(groups.items()):
        d = detect_failures(obstacles[idx], np.stack([positions[i] for i in idx]),
                            np.stack([goals[i] for i in idx]), steps[idx], window=window)
        for row, i in enumerate(idx):
            for k in ("t", "kind", "solved"):
                out[k][i] = d[k][row]
            out["pair"][i], out["agents"][i] = d["pair"][row], d["agents"][row]
    return out


# ----------------------------------------------------------------------------- DDG's cost-gap rule


def unfinished(positions, goals, steps: int) -> np.ndarray:
    """(steps, N) bool: agent ``i`` has not yet reached its goal for the last time at step ``t`` (it is
    off its goal at ``t`` or at some later recorded step). Summed, it is the sum of costs; its sum over
    ``[t, t + k)`` is what the policy spent in that window."""
    pos = np.asarray(positions)[: steps + 1]
    at = np.all(pos == np.asarray(goals)[None], axis=-1)  # (steps + 1, N)
    done_from = np.flip(np.logical_and.accumulate(np.flip(at, 0), axis=0), 0)  # at goal from t on
    return ~done_from[:steps]


def plan_cost(paths, goals) -> int:
    """Sum of costs of a plan ``paths`` (T + 1, N, 2): every agent's last arrival at its goal."""
    return int(unfinished(paths, goals, len(paths) - 1).sum())


def probe_times(steps: int, window: int) -> list[int]:
    """The states the expert plans from: ``0, k, 2k, ...`` before ``steps``, then ``steps``."""
    return list(range(0, int(steps), int(window))) + [int(steps)]


def worst_window(unfinished_steps: np.ndarray, times: list[int], expert_costs: list[float]):
    """MAPF-GPT-DDG's failure point: the window ``[t_j, t_j+1)`` of :func:`probe_times` that lost most.

    Its loss is the policy's cost over the window plus the expert's cost from where the policy arrived
    minus the expert's cost from where the window began,
    ``delta_j = sum(unfinished[t_j:t_j+1]) + C(t_j+1) - C(t_j)``: zero when the policy moved as well as
    the expert would have, positive by the steps it wasted (up to the expert's suboptimality).

    Args:
      unfinished_steps: (steps, N) from :func:`unfinished`; times: :func:`probe_times`;
      expert_costs: the expert's sum of costs from each probed state (0 for a state on the goals; NaN
        where the expert found no plan: the windows next to it get loss -inf and are never chosen).
    Returns:
      ``(t, delta, deltas)``: the start of the worst window (the earliest of equals), its loss, all losses.
    """
    per_step = np.asarray(unfinished_steps).sum(axis=1)
    c = np.asarray(expert_costs, np.float64)
    if len(c) != len(times) or len(times) < 2:
        raise ValueError(f"need one expert cost per probe time (>= 2), got {len(c)} for {len(times)}")
    deltas = np.array([per_step[a:b].sum() for a, b in zip(times[:-1], times[1:])]) + c[1:] - c[:-1]
    deltas = np.where(np.isnan(deltas), -np.inf, deltas)
    j = int(np.argmax(deltas))
    return int(times[j]), float(deltas[j]), deltas
