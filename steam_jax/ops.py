"""Small array primitives that XLA:CPU runs faster than their generic ``jnp`` forms (same results)."""

from __future__ import annotations

import jax.numpy as jnp

from steam_jax.types import Array

_INT32_MAX = 2**31 - 1


def stable_argsort(keys: Array, bound: int | None) -> Array:
    """``jnp.argsort(keys, axis=-1, stable=True)`` for int32 keys in ``[0, bound)``.

    When ``bound * n`` fits in int32 (n = keys.shape[-1], ``bound`` static), the keys and their
    positions are packed into one int32 and sorted once, about 6x faster on CPU than the stable
    argsort's two-operand sort; otherwise it is the argsort.
    """
    n = keys.shape[-1]
    if bound is None or int(bound) * n > _INT32_MAX:
        return jnp.argsort(keys, axis=-1, stable=True)
    packed = keys.astype(jnp.int32) * n + jnp.arange(n, dtype=jnp.int32)
    return (jnp.sort(packed, axis=-1) % n).astype(jnp.int32)


def first_true(mask: Array, size: int) -> Array:
    """``jnp.nonzero(mask, size=size, fill_value=0)[0]`` of a 1-D mask: the positions of the first
    ``size`` True entries in order, 0 where there are fewer (one cumsum and one scatter)."""
    count = jnp.cumsum(mask, dtype=jnp.int32)
    slot = jnp.where(mask & (count <= size), count - 1, size)
    return jnp.zeros((size,), jnp.int32).at[slot].set(jnp.arange(mask.shape[0], dtype=jnp.int32), mode="drop")
