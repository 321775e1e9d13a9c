"""Emergent module: penalise successor cells that are downhill for many visible neighbours.

For agent i and action a with successor ``u = next(p_i, a)`` (a blocked move stays, so it equals the
wait), the density score counts neighbours ``j != i`` in i's observation window for which
``C_j(u) = J_j(u) - J_j(p_j) < 0`` (J_j = j's corrected cost-to-go when the spatial module is on).
"In the window" means active and at Chebyshev distance ``max(|dr|, |dc|) <= R`` from ``p_i``
(R = SteamConfig.window; R = 5 is the 11x11 window of MAPF-GPT/POGEMA). The correction is

    dl_emergent(a) = -alpha * sigma_i * count_i(a),

with sigma_i the population standard deviation of i's logits after the temporal step over its finite
entries (so a -inf "impossible action" logit cannot turn it into NaN). The wait action is penalised
too (the prototype showed that exempting it freezes argmax policies).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from steam_jax import cost2go
from steam_jax.types import Array


@jax.named_scope("steam_emergent")  # the profile's parts (steam_speed.py --trace)
def density_counts(obstacles: Array, positions: Array, active: Array, fields: Array, window: int) -> Array:
    """(N, 5) int32: for each agent i and action a, the number of window neighbours j with C_j(next(p_i, a)) < 0."""
    n, h, w = fields.shape
    nxt = cost2go.next_cells(obstacles, positions)  # (N, 5, 2)
    # Row gathers from the (H*W, N) layout: every successor cell reads all N fields at once (N
    # contiguous floats) instead of N scalar gathers strided by H*W, about 3x cheaper on a 64x64 map.
    by_cell = fields.reshape(n, h * w).T
    vals = by_cell[(nxt[..., 0] * w + nxt[..., 1]).reshape(-1)].reshape(n, 5, n)  # [i, a, j] = J_j(next(p_i, a))
    j_own = by_cell[positions[:, 0] * w + positions[:, 1], jnp.arange(n)]  # (N,) J_j(p_j)
    downhill = (vals < j_own) & jnp.isfinite(j_own)
    cheb = jnp.max(jnp.abs(positions[:, None, :] - positions[None, :, :]), axis=-1)  # (N, N)
    nb = (cheb <= window) & ~jnp.eye(n, dtype=bool) & active[:, None] & active[None, :]  # [i, j] symmetric
    return jnp.sum(downhill & nb[:, None, :], axis=-1, dtype=jnp.int32)


def finite_std(logits: Array) -> Array:
    """(N,) population std of each row over its finite entries (0 if fewer than one)."""
    fin = jnp.isfinite(logits)
    x = jnp.where(fin, logits, 0.0)
    cnt = jnp.maximum(jnp.sum(fin, axis=-1), 1)
    mean = jnp.sum(x, axis=-1) / cnt
    var = jnp.sum(jnp.where(fin, (x - mean[:, None]) ** 2, 0.0), axis=-1) / cnt
    return jnp.sqrt(var)


@jax.named_scope("steam_emergent")  # the profile's parts (steam_speed.py --trace)
def emergent_correction(logits_time: Array, counts: Array, alpha: Array) -> Array:
    """(N, 5) float32 ``-alpha * sigma_i * count_i(a)``."""
    sigma = finite_std(logits_time)
    return (-alpha * sigma[:, None] * counts.astype(jnp.float32)).astype(jnp.float32)
