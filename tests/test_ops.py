"""steam_jax.ops against the jnp forms they replace (exact equality, ties and fills included)."""

import jax
import jax.numpy as jnp
import numpy as np

from steam_jax import ops


def test_stable_argsort_equals_jnp_on_ties():
    keys = jax.random.randint(jax.random.PRNGKey(0), (6, 50), 0, 7)  # many ties
    ref = np.asarray(jnp.argsort(keys, axis=-1, stable=True))
    np.testing.assert_array_equal(np.asarray(ops.stable_argsort(keys, 7)), ref)
    np.testing.assert_array_equal(np.asarray(ops.stable_argsort(keys, None)), ref)
    np.testing.assert_array_equal(np.asarray(ops.stable_argsort(keys, 2**30)), ref)  # too wide to pack: argsort


def test_first_true_equals_nonzero():
    for p, size in ((0.0, 4), (0.05, 8), (0.5, 8), (1.0, 3)):
        m = jax.random.bernoulli(jax.random.PRNGKey(1), p, (97,))
        ref = np.asarray(jnp.nonzero(m, size=size, fill_value=0)[0])
        np.testing.assert_array_equal(np.asarray(ops.first_true(m, size)), ref)


def _guarded(pred, x, obstacles, goals):
    """BFS fields to ``goals`` added to ``x`` where ``pred``: work that reads only its operands."""
    from steam_jax import cost2go

    return ops.at_most_once(pred, lambda c, o, g: c + cost2go.distance_fields(o, g), x, obstacles, goals,
                            name="guarded_bfs")


def test_at_most_once_is_the_conditional_under_vmap_and_stays_guarded():
    from hlo_loops import hoisted_loops  # tests/ helper

    obstacles = jnp.zeros((3, 6, 6), bool).at[:, 2, 1:5].set(True)
    goals = jnp.array([[[0, 0]], [[5, 5]], [[3, 2]]], jnp.int32)
    x = jnp.arange(3 * 6 * 6, dtype=jnp.float32).reshape(3, 1, 6, 6)
    pred = jnp.array([True, False, True])
    fn = jax.jit(jax.vmap(_guarded))
    out = np.asarray(fn(pred, x, obstacles, goals))
    from steam_jax import cost2go

    for b in range(3):
        want = x[b] + cost2go.distance_fields(obstacles[b], goals[b]) if pred[b] else x[b]
        np.testing.assert_array_equal(out[b], np.asarray(want))
    np.testing.assert_array_equal(np.asarray(jax.jit(_guarded)(False, x[0], obstacles[0], goals[0])), x[0])
    # the BFS loop stays inside the guard (it reads only operands, so it is loop-invariant)
    for f, args in ((fn, (pred, x, obstacles, goals)), (jax.jit(_guarded), (True, x[0], obstacles[0], goals[0]))):
        assert hoisted_loops(f.lower(*args).compile().as_text(), "guarded_bfs") == []


def test_at_most_once_returns_the_carrys_own_leaves_that_fn_passes_through():
    """What ``fn`` leaves unchanged comes back as the carry's leaf itself (the batched runner keeps such
    leaves without a select); the leaf it changes is the guarded result."""
    seen = {}

    def probe(pred, carry):
        out = ops.at_most_once(pred, lambda c: {"kept": c["kept"], "changed": c["changed"] + 1}, carry)
        seen["kept"], seen["changed"] = out["kept"] is carry["kept"], out["changed"] is carry["changed"]
        return out

    carry = {"kept": jnp.arange(4.0), "changed": jnp.zeros(4)}
    out = jax.jit(jax.vmap(probe))(jnp.array([True, False, True, False]), carry)
    assert seen == {"kept": True, "changed": False}
    np.testing.assert_array_equal(np.asarray(out["changed"]), [1.0, 0.0, 1.0, 0.0])
    np.testing.assert_array_equal(np.asarray(out["kept"]), np.arange(4.0))


def test_held_leaves_marks_the_named_attributes_at_any_depth():
    """``held_leaves``: True exactly for the leaves under a node's ``held_fields``, nested inside plain
    containers and inside another holder's held or unheld attributes."""
    from typing import Any, ClassVar

    from flax import struct

    @struct.dataclass
    class Holder:
        held_fields: ClassVar[tuple] = ("big",)
        big: Any
        small: Any

    inner = Holder(big=jnp.zeros(3), small=(jnp.zeros(1), None))
    tree = {"a": jnp.ones(2), "h": Holder(big={"x": jnp.ones(4), "y": inner}, small=inner)}
    marks = ops.held_leaves(tree)
    assert marks["a"] is False
    assert marks["h"].big["x"] is True and marks["h"].big["y"].big is True and marks["h"].big["y"].small == (True, None)
    assert marks["h"].small.big is True and marks["h"].small.small == (False, None)
    assert jax.tree_util.tree_structure(marks) == jax.tree_util.tree_structure(tree)
