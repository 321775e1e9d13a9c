"""Small array primitives that XLA:CPU runs faster than their generic ``jnp`` forms (same results),
and the guard that runs costly work only when some episode of a batch needs it."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
from jax import lax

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


def at_most_once(pred: Array, fn: Callable[..., Any], carry: Any, *operands: Any, name: str = "at_most_once") -> Any:
    """``fn(carry, *operands)`` if ``pred`` else ``carry`` (``pred`` a bool scalar), costing nothing
    when no episode of a vmapped batch has ``pred``.

    Under ``vmap`` a ``lax.cond`` becomes a select that runs ``fn`` on every call; a ``while_loop``
    that runs at most once is skipped when no element's predicate holds (the batched loop selects
    per element). The optimization barrier ties ``fn``'s work to the loop carry: without it, XLA's
    loop-invariant code motion hoists whatever reads only ``operands`` out of the loop, and that runs
    every time. ``name``: the scope of ``fn``'s operations in the compiled program.

    A leaf that ``fn`` returns unchanged (the same traced value it was given) comes back as the
    carry's own leaf, not as a loop output, so a caller can tell it did not change (the batched
    runner then keeps it without a per-episode select). Pass large leaves that ``fn`` only reads as
    ``operands``: the loop holds its own copy of every carried leaf, so a carried one is copied on
    every call.
    """
    passed: list[bool] = []

    def body(c):
        _, x = c
        x, ops = lax.optimization_barrier((x, operands))
        with jax.named_scope(name):
            y = fn(x, *ops)
        passed[:] = [a is b for a, b in zip(jax.tree_util.tree_leaves(y), jax.tree_util.tree_leaves(x))]
        return jnp.zeros_like(pred), y

    out = lax.while_loop(lambda c: c[0], body, (jnp.asarray(pred, bool), carry))[1]
    leaves, tree = jax.tree_util.tree_flatten(out)
    return tree.unflatten([c if p else o for o, c, p in zip(leaves, jax.tree_util.tree_leaves(carry), passed)])


def held_leaves(tree: Any) -> Any:
    """``tree`` with every leaf replaced by a Python bool: True for a leaf under an attribute that its
    node's class names in ``held_fields`` (a ``ClassVar`` tuple of attribute names).

    A held attribute is one that changes only inside an update that needs an active agent (STEAM's
    corrected fields: ``SteamState.held_fields``). The batched runner shows a finished episode's step
    an observation without active agents, so such a leaf comes back unchanged there and needs no
    per-episode select against the finished episodes (``runner._batched_episodes``)."""

    def holder(x):
        return isinstance(getattr(type(x), "held_fields", None), tuple)

    def mark(x, held):
        if not holder(x):
            return held
        return x.replace(**{f.name: visit(getattr(x, f.name), held or f.name in type(x).held_fields)
                            for f in dataclasses.fields(x) if f.metadata.get("pytree_node", True)})

    def visit(x, held):
        return jax.tree_util.tree_map(lambda y: mark(y, held), x, is_leaf=holder)

    return visit(tree, False)
