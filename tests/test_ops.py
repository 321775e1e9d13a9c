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
