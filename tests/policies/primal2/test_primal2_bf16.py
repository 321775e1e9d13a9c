"""PRIMAL2's bfloat16 compute (network.py ``dtype='bfloat16'``): convs and matmuls as bf16 x bf16 ->
float32 dots with a custom VJP (docs/cpu_stack.md "PRIMAL2").

* the dot-form conv equals float32 math on bf16-rounded operands, forward and both gradients, on every
  code path (im2col / row shifts, SAME / VALID);
* the traced bf16 network has no conv left and only bf16 x bf16 -> f32 dots, forward and backward;
* bf16 logits stay close to float32 and pick the same action on the official observer's 592 reference
  observations; bf16 gradients stay close to float32 ones (also with jit-time constant inputs);
* the trainer's bf16 step runs and reduces the loss on a tiny batch.
The float32 path is covered bit for bit by the official-graph parity tests in test_primal2_network.py.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from steam_jax.policies.primal2 import network as net

from jaxpr_walk import primitives  # tests/ helper
from conftest import SHARED  # the one place ../shared is resolved

OBS_DIR = SHARED / "primal2-reference" / "observations"


def _round(a):
    return jnp.asarray(a, jnp.float32).astype(jnp.bfloat16).astype(jnp.float32)


def _rel(a, b):
    return float(jnp.linalg.norm(jnp.asarray(a) - jnp.asarray(b)) / jnp.linalg.norm(jnp.asarray(b)))


def _xla_conv(x, w, padding):
    return lax.conv_general_dilated(x, w, (1, 1), padding, dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                    precision=lax.Precision.HIGHEST)


# (batch, side, in channels, out channels, kernel, padding): im2col (k*k*C <= 512) and row-shift paths
CONV_CASES = [(3, 11, 11, 16, 3, "SAME"), (2, 5, 72, 24, 3, "SAME"), (3, 2, 128, 40, 2, "VALID"),
              (2, 7, 40, 8, 3, "VALID"), (2, 6, 64, 8, 3, "VALID")]


@pytest.mark.parametrize("b,side,c,f,k,padding", CONV_CASES)
def test_dot_conv_is_float32_math_on_bf16_operands(b, side, c, f, k, padding):
    kx, kw, kg = jax.random.split(jax.random.PRNGKey(side * c + k), 3)
    x = jax.random.normal(kx, (b, side, side, c))
    w = jax.random.normal(kw, (k, k, c, f))
    y, vjp = jax.vjp(lambda x, w: net._conv_bf16_f32(x, w, padding), x, w)
    g = jax.random.normal(kg, y.shape)
    dx, dw = vjp(g)
    y_ref, vjp_ref = jax.vjp(lambda x, w: _xla_conv(x, w, padding), _round(x), _round(w))
    dx_ref, dw_ref = vjp_ref(_round(g))  # the VJP rounds the cotangent to bf16 too
    assert y.shape == y_ref.shape and y.dtype == dx.dtype == dw.dtype == jnp.float32
    for got, want in ((y, y_ref), (dx, dx_ref), (dw, dw_ref)):
        assert _rel(got, want) < 1e-5
    # and it really computes on bf16 operands (float32 operands differ by ~bf16 epsilon)
    assert _rel(y, _xla_conv(x, w, padding)) > 1e-4


def test_bad_padding_is_refused():
    with pytest.raises(ValueError, match="padding"):
        net._conv_bf16_f32(jnp.zeros((1, 4, 4, 2)), jnp.zeros((3, 3, 2, 2)), "FULL")


@pytest.fixture(scope="module")
def params(primal2_noisy_params):
    return primal2_noisy_params()


@pytest.fixture(scope="module")
def observations():
    files = sorted(OBS_DIR.glob("scene_*.npz"))
    if not files:
        pytest.skip(f"no reference observations in {OBS_DIR}")
    scenes = [np.load(f) for f in files]
    maps = np.concatenate([s["maps"] for s in scenes]).astype(np.float32)
    vectors = np.concatenate([s["vectors"] for s in scenes]).astype(np.float32)
    assert maps.shape == (592, 11, 11, 11)  # 40 scenes, every agent's official observation
    return maps, vectors


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_traced_forward_and_backward_compute_in_the_dtype(params, dtype):
    b, t = 2, 3
    maps, vec = jnp.zeros((b, t, 11, 11, 11)), jnp.zeros((b, t, 3))

    def loss(p):
        logits, value, _ = net.network_apply_sequence(p, maps, vec, net.zero_carry(b), dtype=dtype)
        return jnp.sum(logits) + jnp.sum(value)

    prims = list(primitives(jax.make_jaxpr(jax.grad(loss))(params).jaxpr))
    convs = [p for p in prims if p[0] == "conv_general_dilated"]
    dots = [p[1:] for p in prims if p[0] == "dot_general" and p[2].startswith(("float", "bfloat"))]
    if dtype == "float32":
        assert convs and {d for d in dots} == {(("float32", "float32"), "float32")}
    else:
        # 7 convs (im2col or row-shift dots, forward, input and kernel gradients) + 8 matmuls:
        # many dots, every one bf16 x bf16 -> f32, and no conv left for XLA to run in float32
        assert not convs and len(dots) > 40
        assert {d for d in dots} == {(("bfloat16", "bfloat16"), "float32")}


def test_bf16_forward_matches_float32_on_reference_observations(params, observations):
    maps, vec = observations
    n = maps.shape[0]
    out = {dt: net.network_apply(params, maps, vec, net.zero_carry(n), dtype=dt) for dt in ("float32", "bfloat16")}
    (l32, v32, _), (l16, v16, c16) = out["float32"], out["bfloat16"]
    assert l16.dtype == v16.dtype == c16[0].dtype == c16[1].dtype == jnp.float32
    scale = float(jnp.max(jnp.abs(l32)))
    err = float(jnp.max(jnp.abs(l16 - l32)))
    assert 0 < err < 0.03 * scale  # bf16 really used, and the same function
    assert float(jnp.max(jnp.abs(v16 - v32))) < 0.03 * float(jnp.max(jnp.abs(v32)))
    agree = float(jnp.mean(jnp.argmax(l16, -1) == jnp.argmax(l32, -1)))
    assert agree >= 0.98, agree
    # a sequence (trunk on all steps, LSTM scan) in bf16 tracks float32 step after step
    seq_m, seq_v = maps[:512].reshape(32, 16, 11, 11, 11), vec[:512].reshape(32, 16, 3)
    s32 = net.network_apply_sequence(params, seq_m, seq_v, net.zero_carry(32))[0]
    s16 = net.network_apply_sequence(params, seq_m, seq_v, net.zero_carry(32), dtype="bfloat16")[0]
    assert float(jnp.max(jnp.abs(s16 - s32))) < 0.03 * float(jnp.max(jnp.abs(s32)))
    assert float(jnp.mean(jnp.argmax(s16, -1) == jnp.argmax(s32, -1))) >= 0.98


def test_bf16_gradients_track_float32(params, observations):
    """Per-layer gradient error against float32. The inputs are numpy constants captured by the jitted
    function: without the optimization barrier in network._conv_operands, XLA (jaxlib 0.10.2)
    constant-folded the first conv's uint16 window chain into a wrong kernel gradient (error ~1.1)."""
    maps, vec = observations
    m, v = maps[:64].reshape(8, 8, 11, 11, 11), vec[:64].reshape(8, 8, 3)
    labels = np.random.default_rng(2).integers(0, 5, (8, 8))

    def grads(dtype):
        def loss(p):
            logits, _, _ = net.network_apply_sequence(p, m, v, net.zero_carry(8), dtype=dtype)
            return -jnp.mean(jnp.take_along_axis(jax.nn.log_softmax(logits), labels[..., None], -1))
        return jax.jit(jax.grad(loss))(params)

    g32, g16 = grads("float32"), grads("bfloat16")
    for layer in g32:
        for name in g32[layer]:
            assert g16[layer][name].dtype == jnp.float32
            if layer == "value":  # the value head gets no gradient from this loss
                continue
            assert _rel(g16[layer][name], g32[layer][name]) < 0.15, (layer, name)


def test_bf16_train_step_runs_and_reduces_loss():
    from steam_jax.train import primal2_trainer as tr

    n, t_len = 4, 4
    obstacles = np.zeros((11, 11), bool)
    obstacles[5, 2:9] = True
    ep = {"obstacles": obstacles, "starts": np.array([[0, 0], [0, 10], [10, 0], [10, 10]], np.int32),
          "goals": np.array([[10, 10], [10, 0], [0, 10], [0, 0]], np.int32), "map_shape": np.array([11, 11], np.int32)}
    cfg = tr.Primal2TrainConfig(lanes=((n, 1),), chunk_len=t_len, dtype="bfloat16", lr=1e-3, warmup_steps=0)
    rng = np.random.default_rng(0)
    acts = (jnp.asarray(rng.integers(0, 5, (1, t_len, n)), jnp.int32),)
    labels = (jnp.asarray(rng.integers(0, 5, (1, t_len, n)), jnp.int32),)
    valid = (jnp.ones((1, t_len), bool),)
    groups0 = (tr._empty_group_state(1, ep, cfg.replay_on_target),)
    params = net.init_params(jax.random.PRNGKey(0))
    opt_state = tr.make_optimizer(cfg).init(params)
    step = tr.make_train_step(cfg)
    losses = []
    for _ in range(6):  # the same chunk every step (the step donates its lanes: pass a copy)
        groups = jax.tree_util.tree_map(jnp.copy, groups0)
        params, opt_state, _, m = step(params, opt_state, groups, acts, labels, valid)
        losses.append(float(m["loss"]))
        assert np.isfinite(float(m["grad_norm"])) and float(m["valid"]) == n * t_len
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(params))  # params stay float32
    assert abs(losses[0] - np.log(5)) < 0.3  # the official init starts near uniform
    assert losses[-1] < 0.8 * losses[0], losses
