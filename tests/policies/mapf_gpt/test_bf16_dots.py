"""MAPF-GPT's bf16 matmul forms (steam_jax/policies/mapf_gpt/model.py): the bf16 x bf16 -> f32 einsum
and its custom VJP against plain float32 math on the same bf16-rounded values, and both model forms
against float32."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax.policies.mapf_gpt import model as gpt

TINY = gpt.GPTConfig(n_layer=2, n_head=2, n_embd=16)
# every spec the model uses (dense, head-major attention, the last block's folded attention, tied head)
SPECS = [("mk,kn->mn", (24, 16), (16, 48)), ("zyqc,zykc->zyqk", (2, 2, 8, 8), (2, 2, 8, 8)),
         ("zyqk,zykc->zyqc", (2, 2, 8, 8), (2, 2, 8, 8)), ("zyc,zjc->zyj", (2, 3, 8), (2, 16, 8)),
         ("zyj,zkj->zyk", (3, 2, 16), (3, 8, 16)), ("zyk,zkj->zyj", (3, 2, 8), (3, 8, 16)),
         ("zyj,zjc->zyc", (2, 3, 16), (2, 16, 8)), ("bd,vd->bv", (3, 16), (67, 16))]


def _bf(x):
    return np.asarray(jnp.asarray(x, jnp.float32).astype(jnp.bfloat16).astype(jnp.float32), np.float64)


@pytest.mark.parametrize("spec,sa,sb", SPECS)
def test_bf16_einsum_and_vjp_equal_f32_math_on_rounded_operands(spec, sa, sb):
    ka, kb, kg = jax.random.split(jax.random.PRNGKey(1), 3)
    a, b = jax.random.normal(ka, sa), jax.random.normal(kb, sb)
    out, vjp = jax.vjp(lambda a, b: gpt._einsum_bf16_f32(spec, a, b), a, b)
    assert out.dtype == jnp.float32
    want = np.einsum(spec, _bf(a), _bf(b))
    np.testing.assert_allclose(np.asarray(out), want, rtol=1e-5, atol=1e-5)
    g = jax.random.normal(kg, out.shape)
    da, db = vjp(g)
    assert da.dtype == a.dtype and db.dtype == b.dtype  # f32 primals get f32 cotangents (no bf16 rounding)
    ga, gb = gpt._grad_specs(spec)
    np.testing.assert_allclose(np.asarray(da), np.einsum(ga, _bf(g), _bf(b)), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(db), np.einsum(gb, _bf(a), _bf(g)), rtol=1e-5, atol=1e-5)


def test_bf16_forms_close_to_float32_forward_and_gradients():
    params = gpt.init_params(TINY, jax.random.PRNGKey(0))
    tok = jnp.asarray(np.random.default_rng(0).integers(0, 67, (6, 256)), jnp.int32)
    lab = jnp.asarray([0, 1, 2, 3, 4, 0])

    def loss(p, module):
        lg = module.apply({"params": p}, tok)
        return -jnp.take_along_axis(jax.nn.log_softmax(lg), lab[:, None], 1).mean()

    def grad(module):  # jitted: op-by-op grad of a transformer costs ~10x its compile
        return jax.jit(jax.grad(lambda p: loss(p, module)))(params)

    f32 = np.asarray(gpt.apply(TINY, params, tok))
    g32 = grad(gpt.make_module(TINY))
    for form in gpt.BF16_DOTS:
        out = np.asarray(gpt.apply(TINY, params, tok, dtype="bfloat16", bf16_dot=form))
        assert out.dtype == np.float32
        assert np.abs(out - f32).max() < 0.02 * max(1.0, np.abs(f32).max()), form
        g = grad(gpt.make_module(TINY, "bfloat16", form))
        for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(g), jax.tree_util.tree_leaves(g32)):
            assert x.dtype == jnp.float32
            err = float(jnp.abs(x - y).max() / (jnp.abs(y).max() + 1e-12))
            assert err < 0.05, (form, jax.tree_util.keystr(path), err)
    # same param tree for every form (checkpoints are interchangeable)
    shapes = {f: jax.tree_util.tree_map(jnp.shape, jax.eval_shape(gpt.make_module(TINY, "bfloat16", f).init,
                                                                  jax.random.PRNGKey(0), tok)) for f in gpt.BF16_DOTS}
    assert shapes["f32-out"] == shapes["bf16-out"]


def test_bf16_form_choice_and_bad_values():
    assert gpt.resolve_bf16_dot("bf16-out") == "bf16-out"
    auto = gpt.resolve_bf16_dot(None)
    assert auto in gpt.BF16_DOTS
    if jax.default_backend() != "cpu":
        assert auto == "f32-out"
    with pytest.raises(ValueError, match="bf16_dot"):
        gpt.resolve_bf16_dot("f16-out")
    with pytest.raises(ValueError, match="bf16_dot"):
        gpt.apply(TINY, gpt.init_params(TINY, jax.random.PRNGKey(0)), np.zeros((1, 256), np.int32),
                  dtype="bfloat16", bf16_dot="fast")
