"""Temporal module: delay a minimum set of agents at their earliest unresolvable congestion point.

For each agent of the cover, ``(v_i, h_i)`` is its earliest residual point (smallest h; the vertex is
the agent's own predicted cell at that offset, unique per h; a pair listed at several offsets is one
edge of the cover's graph, but all its offsets compete for the earliest). Each step the logit of action a is
corrected by

    dl_time(a) = -lambda_i * max(0, J(p, v_i) - J(next(p, a), v_i)),
    lambda_i   = gamma_time / (h_i + eps) + gamma_dist / (J(p, v_i) + eps),

with ``J(., v)`` the static unit distance to v (one BFS field per delayed agent, computed at the
update into ``max_delayed`` fixed slots, depth-limited to ``H + update_interval + 1``; beyond it
the correction is 0). Waits and moves that do not approach v are untouched.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from steam_jax import cost2go
from steam_jax.steam.vertex_cover import min_vertex_cover
from steam_jax.types import Array


def bounded_distance_fields(obstacles: Array, sources: Array, max_depth: int, active: Array | None = None) -> Array:
    """Unit BFS distance from each source, cut at ``max_depth`` (+inf beyond; static depth).

    The temporal term only needs ``J(., v)`` around the agent: v is at most H steps ahead on its
    path and the agent moves at most ``update_interval`` cells before the next update, so a BFS of
    depth ``H + update_interval + 1`` gives exactly the values that can be read. ``active``: only
    the slots in use are searched (the others are all +inf and never read).
    """
    return cost2go.bfs_fields(obstacles, sources, max_depth, active)


def earliest_points(num_agents: int, agents: Array, h: Array, residual: Array, paths: Array):
    """Earliest residual offset per agent.

    Args:
      agents: (K, 2) int32, h: (K,) int32, residual: (K,) bool, paths: (N, H + 1, 2).
    Returns:
      has: (N,) bool, h_min: (N,) int32 (large where none), cell: (N, 2) int32 = paths[i, h_min].
    """
    big = jnp.int32(paths.shape[1] + 1)
    hh = jnp.where(residual, h, big)
    h_min = jnp.full((num_agents,), big, jnp.int32).at[agents[:, 0]].min(hh).at[agents[:, 1]].min(hh)
    has = h_min < big
    hc = jnp.clip(h_min, 0, paths.shape[1] - 1)
    cell = paths[jnp.arange(num_agents), hc]
    return has, jnp.where(has, h_min, big), cell


@jax.named_scope("steam_delays")  # the profile's parts (steam_speed.py --trace)
def select_delayed(
    obstacles: Array,
    agents: Array,
    h: Array,
    residual: Array,
    paths: Array,
    num_agents: int,
    max_delayed: int,
    exact_limit: int,
    max_depth: int,
    forbidden: Array | None = None,
):
    """Cover the residual conflict graph and prepare the delayed agents' fixed slots.

    ``forbidden`` (N,) bool: agents the cover must not choose (parked agents, whose correction would
    be zero for every action); the other agent of each of their residual points is chosen instead.

    Returns a dict with ``cover`` (N,) bool, ``cover_exact`` () bool, ``slot`` (N,) int32 (-1 = not
    delayed), ``cell`` (N, 2), ``h`` (N,) int32, ``vfields`` (S, H, W) unit distance to each slot's v,
    ``overflow`` () int32 (cover members without a slot).
    """
    cover, exact = min_vertex_cover(agents, residual, num_agents, exact_limit, forbidden)
    has, h_min, cell = earliest_points(num_agents, agents, h, residual, paths)
    selected = cover & has
    s = min(max_delayed, num_agents)
    # most urgent (smallest h) first, then lowest id
    key = jnp.where(selected, h_min, jnp.iinfo(jnp.int32).max)
    idx = jnp.argsort(key, stable=True)[:s]
    count = jnp.sum(selected, dtype=jnp.int32)
    slot_ok = selected[idx]
    slot = jnp.full((num_agents,), -1, jnp.int32).at[jnp.where(slot_ok, idx, num_agents)].set(
        jnp.arange(s, dtype=jnp.int32), mode="drop"
    )
    vfields = bounded_distance_fields(obstacles, cell[idx], max_depth, slot_ok)
    return {
        "cover": cover,
        "cover_exact": exact,
        "slot": slot,
        "cell": cell,
        "h": h_min,
        "vfields": vfields,
        "overflow": jnp.maximum(count - s, 0),
    }


@jax.named_scope("steam_temporal")  # the profile's parts (steam_speed.py --trace)
def temporal_correction(
    obstacles: Array,
    positions: Array,
    slot: Array,
    h_eff: Array,
    vfields: Array,
    gamma_time: Array,
    gamma_dist: Array,
    eps: Array,
) -> Array:
    """(N, 5) float32 logit correction ``dl_time`` (zero for agents without an active delay).

    Args:
      positions: (N, 2) current cells. slot: (N,) int32 (-1 = none). h_eff: (N,) current offset h_i
        (aged or not, see SteamConfig.temporal_aging); delays with h_eff < 1 are inactive.
      vfields: (S, H, W) unit distance to each slot's vertex.
    """
    s = vfields.shape[0]
    on = (slot >= 0) & (h_eff >= 1)
    sl = jnp.clip(slot, 0, s - 1)
    nxt = cost2go.next_cells(obstacles, positions)  # (N, 5, 2)
    vf = vfields[sl]  # (N, H, W)
    j_next = cost2go.field_at(vf, nxt)  # (N, 5)
    j_here = j_next[:, 0]
    progress = jnp.maximum(j_here[:, None] - j_next, 0.0)
    lam = gamma_time / (h_eff.astype(jnp.float32) + eps) + gamma_dist / (j_here + eps)
    dl = -lam[:, None] * progress
    ok = on[:, None] & jnp.isfinite(dl)
    return jnp.where(ok, dl, 0.0).astype(jnp.float32)
