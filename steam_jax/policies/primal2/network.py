"""PRIMAL2's actor-critic network in Flax linen: exactly the official ``Ray_ACNet.py`` graph.

Ports ``Ray_ACNet.py`` of PRIMAL2 (Damani et al. 2021, github.com/marmotlab/PRIMAL2); docs/primal2.md
"Network and checkpoints".

* input maps ``(B, 11, 11, 11)`` channels first, as the observer returns them; transposed to NHWC
  inside (H = window rows, W = window cols), as the official graph does;
* two VGG blocks: 3 x (conv 3x3/128 SAME + ReLU), then maxpool 2x2 stride 2 VALID (11 -> 5 -> 2);
* conv 2x2 VALID -> 500 (no activation), flatten, ReLU;
* goal branch: FC 3 -> 12 + ReLU; ``hidden_input = concat([conv 500, goal 12])`` (512);
* ``h1 = ReLU(FC(hidden_input))``, ``h2 = FC(h1)`` (linear), ``h3 = ReLU(h2 + hidden_input)``;
* LSTM 512 in TF ``BasicLSTMCell`` layout: ``z = [x, h] @ kernel[1024, 2048] + bias``, gates
  (i, j, f, o), ``c' = c*sig(f + 1) + sig(i)*tanh(j)``, ``h' = tanh(c')*sig(o)``; the forget bias
  1.0 is added at run time, never stored (so converted TF biases are copied unchanged);
* bias-free heads on the LSTM output: policy logits (5, PRIMAL2's action order: stay, right(col+1),
  down(row+1), left(col-1), up(row-1)) and value (1).

Public functions: :func:`network_apply` (one step per agent, the official tester's protocol),
:func:`network_apply_sequence` (a ``lax.scan`` over T for truncated BPTT), :func:`init_params`,
:func:`zero_carry`, :func:`check_params`, :func:`param_shapes`, :func:`num_params`.

Precision: ``dtype='float32'`` (default) runs every conv/matmul at ``Precision.HIGHEST`` so results
match TF float32 on CPU within ~1e-6 even on accelerators whose default is TF32/bf16.
``dtype='bfloat16'`` runs every conv and matmul as bf16 x bf16 -> float32 dots (bf16 operands,
float32 accumulation and outputs), for training speed; bias adds, ReLUs, pooling, LSTM gates, the
carry and the outputs stay float32, and params are stored float32 either way. XLA:CPU runs a bf16
``conv_general_dilated`` as a float32 conv (it converts the operands), and on jaxlib 0.10.2 its
weight-gradient conv is ~4x slower than 0.7.1's, so the bf16 convs are written as dots
(:func:`_conv_bf16_f32`: im2col or row-shifted dots, custom VJP whose gradients are bf16 dots too);
see docs/cpu_stack.md "PRIMAL2".
"""

from __future__ import annotations

import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from steam_jax.policies.mapf_gpt.model import _einsum_bf16_f32, _flat, raise_on_shape_diff

OBS_SIZE = 11
NUM_CHANNELS = 11
VECTOR_SIZE = 3
NUM_ACTIONS = 5
RNN_SIZE = 512
GOAL_FEATURES = 12
CONV_FEATURES = RNN_SIZE - GOAL_FEATURES  # 500
FORGET_BIAS = 1.0
#: Parameter count of the official network (checked by the tests).
NUM_PARAMS = 3_634_852

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def _compute_dtype(dtype) -> Any:
    if dtype is None:
        return jnp.float32
    name = dtype if isinstance(dtype, str) else jnp.dtype(dtype).name
    if name not in _DTYPES:
        raise ValueError(f"compute dtype must be 'float32' or 'bfloat16', got {dtype!r}")
    return _DTYPES[name]


# ---- initialisers (the official ones, for training from scratch) ----

def _tf_variance_scaling(key, shape, dtype=jnp.float32):
    """tf.contrib ``variance_scaling_initializer()``: factor 2, fan-in, truncated normal (+-2 sigma)
    with sigma = sqrt(1.3 * 2 / fan_in) (contrib's 1.3 compensates the truncation)."""
    fan_in = int(np.prod(shape[:-1]))
    std = math.sqrt(1.3 * 2.0 / fan_in)
    return std * jax.random.truncated_normal(key, -2.0, 2.0, shape, dtype)


def _normalized_columns(std):
    """PRIMAL's ``normalized_columns_initializer(std)``: Gaussian, each output column rescaled to L2
    norm ``std``."""
    def init(key, shape, dtype=jnp.float32):
        w = jax.random.normal(key, shape, dtype)
        return w * (std / jnp.sqrt(jnp.sum(w * w, axis=0, keepdims=True)))
    return init


# ---- layers (explicit lax ops, so precision and accumulation dtype are under our control) ----

class _Conv(nn.Module):
    features: int
    kernel_size: int
    padding: str
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):  # x (B, H, W, C) float32
        k = self.kernel_size
        kernel = self.param("kernel", _tf_variance_scaling, (k, k, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        if self.dtype != jnp.float32:
            return _conv_bf16_f32(x, kernel, self.padding) + bias
        y = lax.conv_general_dilated(
            x.astype(self.dtype), kernel.astype(self.dtype), (1, 1), self.padding,
            dimension_numbers=("NHWC", "HWIO", "NHWC"), precision=_precision(self.dtype),
            preferred_element_type=jnp.float32)
        return y + bias


class _Dense(nn.Module):
    features: int
    use_bias: bool = True
    kernel_init: Any = nn.initializers.glorot_uniform()
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", self.kernel_init, (x.shape[-1], self.features))
        y = _matmul(x, kernel, self.dtype)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return y


def _precision(dtype):
    return lax.Precision.HIGHEST if dtype == jnp.float32 else lax.Precision.DEFAULT


def _matmul(x, w, dtype):
    if dtype != jnp.float32:  # 2-D bf16 x bf16 -> f32 dot with bf16 gradient dots (mapf_gpt.model)
        y = _einsum_bf16_f32("mk,kn->mn", x.reshape(-1, x.shape[-1]), w)
        return y.reshape(*x.shape[:-1], w.shape[-1])
    return jnp.matmul(x.astype(dtype), w.astype(dtype), precision=_precision(dtype),
                      preferred_element_type=jnp.float32)


# ---- bf16 convs as bf16 x bf16 -> f32 dots (stride 1, NHWC / HWIO) ----
#
# Why: XLA:CPU (jaxlib 0.7.1 and 0.10.2) converts a bf16 conv's operands to float32 and runs a float32
# conv, so bf16 convs gain nothing, while bf16 dots run 3-8x faster on jaxlib 0.10.2 (AMX). And the
# autodiff transpose of a bf16 conv with a float32 result mixes bf16 and f32 operands, which jax 0.7.1
# refuses outright. So a bf16 conv here is a sum of dots over shifted windows of the padded input:
# one im2col dot when the patch (kh*kw*C) is short (the 11-channel input conv, the 2x2 conv to 500),
# else kh dots over row shifts of the kw column-shifted windows concatenated on channels (K = kw*C:
# 384 for the 128-channel 3x3 convs; measured faster than 9 dots or a 9x im2col on this CPU, where
# these layers are bound by memory traffic). Pads/concats go through a uint16 view of the bf16 data:
# XLA:CPU would otherwise do them in float32 (convert, copy, convert back).
_IM2COL_MAX_K = 512


def _u16(a):
    return lax.bitcast_convert_type(a, jnp.uint16)


def _bf16(a):
    return lax.bitcast_convert_type(a, jnp.bfloat16)


def _same_pads(k: int, padding: str) -> tuple:
    if padding == "SAME":  # TF: total k-1, the smaller half before
        return ((k - 1) // 2, k - 1 - (k - 1) // 2)
    if padding == "VALID":
        return (0, 0)
    raise ValueError(f"padding must be 'SAME' or 'VALID', got {padding!r}")


def _conv_operands(x16, kshape, pads):
    """-> (list of (lhs (M, K) bf16, rows of the (kh*kw*C, F) kernel it multiplies), (B, OH, OW)).

    The kernel rows of term r are ``kernel.reshape(-1, F)[r*K:(r+1)*K]`` (HWIO order, C fastest)."""
    b, h, w, c = x16.shape
    kh, kw = kshape
    oh, ow = h + sum(pads[0]) - kh + 1, w + sum(pads[1]) - kw + 1
    # the barrier stops XLA from constant-folding the uint16 chain when x is a jit-time constant
    # (jaxlib 0.10.2 folded it to wrong kernel gradients, caught by tests/policies/primal2/test_primal2_bf16.py)
    xp = jnp.pad(_u16(lax.optimization_barrier(x16)), ((0, 0), pads[0], pads[1], (0, 0)))
    if kh * kw * c <= _IM2COL_MAX_K:
        p = jnp.concatenate([xp[:, i:i + oh, j:j + ow] for i in range(kh) for j in range(kw)], axis=-1)
        return [_bf16(p).reshape(b * oh * ow, kh * kw * c)], (b, oh, ow)
    cols = jnp.concatenate([xp[:, :, j:j + ow] for j in range(kw)], axis=-1)  # (B, H+pad, OW, kw*C)
    return [_bf16(cols[:, i:i + oh]).reshape(b * oh * ow, kw * c) for i in range(kh)], (b, oh, ow)


def _conv_dots(x16, w16, pads):
    """bf16 x (B, H, W, C), bf16 w (kh, kw, C, F) -> float32 (B, OH, OW, F)."""
    kh, kw, _, f = w16.shape
    lhs, (b, oh, ow) = _conv_operands(x16, (kh, kw), pads)
    wf, k = w16.reshape(-1, f), lhs[0].shape[1]
    y = sum(jnp.einsum("mk,kn->mn", a, wf[r * k:(r + 1) * k], preferred_element_type=jnp.float32)
            for r, a in enumerate(lhs))
    return y.reshape(b, oh, ow, f)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _conv_bf16_f32(x, w, padding):
    """``conv(x, w)`` (stride 1, 'SAME'/'VALID', NHWC x HWIO) with bf16 operands, float32 result.

    Custom VJP: the input gradient is the full correlation of the bf16-rounded cotangent with the
    flipped kernel, the kernel gradient ``windows^T @ cotangent``, both bf16 x bf16 -> f32 dots;
    they come back in the primal dtypes (float32 params get unrounded float32 gradients)."""
    p = _same_pads(w.shape[0], padding), _same_pads(w.shape[1], padding)
    return _conv_dots(x.astype(jnp.bfloat16), w.astype(jnp.bfloat16), p)


def _conv_bf16_f32_fwd(x, w, padding):
    x16, w16 = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    p = _same_pads(w.shape[0], padding), _same_pads(w.shape[1], padding)
    # zero-size arrays carry the primal dtypes (residuals must be arrays)
    return _conv_dots(x16, w16, p), (x16, w16, jnp.zeros((0,), x.dtype), jnp.zeros((0,), w.dtype))


def _conv_bf16_f32_bwd(padding, res, g):
    x16, w16, x_dt, w_dt = res
    kh, kw, c, f = w16.shape
    p = _same_pads(kh, padding), _same_pads(kw, padding)
    g16 = g.astype(jnp.bfloat16)
    # dx: pad the cotangent by (k-1-lo, k-1-hi) and correlate with the flipped, in/out-swapped kernel
    full = tuple((k - 1 - lo, k - 1 - hi) for k, (lo, hi) in zip((kh, kw), p))
    dx = _conv_dots(g16, jnp.transpose(w16[::-1, ::-1], (0, 1, 3, 2)), full)
    lhs, _ = _conv_operands(x16, (kh, kw), p)
    gf = g16.reshape(-1, f)
    dw = jnp.concatenate([jnp.einsum("mk,mn->kn", a, gf, preferred_element_type=jnp.float32) for a in lhs])
    return dx.astype(x_dt.dtype), dw.reshape(kh, kw, c, f).astype(w_dt.dtype)


_conv_bf16_f32.defvjp(_conv_bf16_f32_fwd, _conv_bf16_f32_bwd)


class Primal2LSTMCell(nn.Module):
    """TF ``BasicLSTMCell(512)`` layout: one kernel ``[in + 512, 4*512]`` over ``[x, h]``, gates
    (i, j, f, o), forget bias added at run time.

    The product is split as ``x @ kernel[:in] + h @ kernel[in:]`` (the same sum): the x half does not
    depend on the carry, so a sequence computes it for all T steps in one matmul (:meth:`project`)
    and only the h half runs inside the scan (:meth:`step`).
    """

    features: int = RNN_SIZE
    input_size: int = RNN_SIZE
    dtype: Any = jnp.float32

    def setup(self):
        self.kernel = self.param("kernel", nn.initializers.glorot_uniform(),
                                 (self.input_size + self.features, 4 * self.features))
        self.bias = self.param("bias", nn.initializers.zeros_init(), (4 * self.features,))

    def project(self, x):
        """x (..., in) -> x @ kernel[:in] + bias (..., 4*features) float32."""
        return _matmul(x, self.kernel[: self.input_size], self.dtype) + self.bias

    def step(self, carry, xz):
        """carry (c, h) each (B, features), xz = project(x) (B, 4*features) -> new carry (c', h')."""
        c, h = carry
        z = xz + _matmul(h, self.kernel[self.input_size:], self.dtype)
        i, j, f, o = jnp.split(z, 4, axis=-1)
        c = c * jax.nn.sigmoid(f + FORGET_BIAS) + jax.nn.sigmoid(i) * jnp.tanh(j)
        h = jnp.tanh(c) * jax.nn.sigmoid(o)
        return c, h

    def __call__(self, carry, x):
        return self.step(carry, self.project(x))


class Primal2Net(nn.Module):
    """The PRIMAL2 network. ``__call__(maps, vectors, carry) -> (logits, value, carry)`` is one step."""

    dtype: Any = jnp.float32

    def setup(self):
        d = self.dtype
        self.conv1a = _Conv(128, 3, "SAME", d)
        self.conv1b = _Conv(128, 3, "SAME", d)
        self.conv1c = _Conv(128, 3, "SAME", d)
        self.conv2a = _Conv(128, 3, "SAME", d)
        self.conv2b = _Conv(128, 3, "SAME", d)
        self.conv2c = _Conv(128, 3, "SAME", d)
        self.conv3 = _Conv(CONV_FEATURES, 2, "VALID", d)
        self.goal_fc = _Dense(GOAL_FEATURES, dtype=d)
        self.h1 = _Dense(RNN_SIZE, dtype=d)
        self.h2 = _Dense(RNN_SIZE, dtype=d)
        self.lstm = Primal2LSTMCell(RNN_SIZE, RNN_SIZE, d)
        self.policy = _Dense(NUM_ACTIONS, use_bias=False, kernel_init=_normalized_columns(1.0 / NUM_ACTIONS), dtype=d)
        self.value = _Dense(1, use_bias=False, kernel_init=_normalized_columns(1.0), dtype=d)

    def trunk(self, maps, vectors):
        """maps (B, 11, 11, 11) channels first, vectors (B, 3) -> h3 (B, 512) float32."""
        x = jnp.transpose(maps.astype(jnp.float32), (0, 2, 3, 1))  # NCHW -> NHWC, as the official graph
        for conv in (self.conv1a, self.conv1b, self.conv1c):
            x = nn.relu(conv(x))
        x = nn.max_pool(x, (2, 2), strides=(2, 2), padding="VALID")  # 11 -> 5
        for conv in (self.conv2a, self.conv2b, self.conv2c):
            x = nn.relu(conv(x))
        x = nn.max_pool(x, (2, 2), strides=(2, 2), padding="VALID")  # 5 -> 2
        x = self.conv3(x)  # (B, 1, 1, 500), no activation before the flatten
        conv_features = nn.relu(x.reshape(x.shape[0], -1))
        goal = nn.relu(self.goal_fc(vectors.astype(jnp.float32)))
        hidden_input = jnp.concatenate([conv_features, goal], axis=-1)
        h1 = nn.relu(self.h1(hidden_input))  # official dropout has keep_prob 1: a no-op
        h2 = self.h2(h1)
        return nn.relu(h2 + hidden_input)

    def project(self, h3):
        return self.lstm.project(h3)

    def step(self, carry, xz):
        return self.lstm.step(carry, xz)

    def heads(self, h):
        """LSTM output (..., 512) -> (logits (..., 5), value (...,))."""
        return self.policy(h), self.value(h)[..., 0]

    def __call__(self, maps, vectors, carry):
        h3 = self.trunk(maps, vectors)
        carry = self.step(carry, self.project(h3))
        logits, value = self.heads(carry[1])
        return logits, value, carry


@functools.lru_cache(maxsize=None)
def make_module(dtype: str = "float32") -> Primal2Net:
    return Primal2Net(dtype=_compute_dtype(dtype))


def _dtype_name(dtype) -> str:
    return jnp.dtype(_compute_dtype(dtype)).name


# ---- validation (trace time: shapes only, so it also works on tracers) ----

def _check_carry(carry, batch: int, what: str = "carry") -> tuple:
    if not isinstance(carry, (tuple, list)) or len(carry) != 2:
        raise ValueError(f"{what} must be a pair (c, h) of (B, {RNN_SIZE}) arrays, got {type(carry).__name__}"
                         + (f" of length {len(carry)}" if isinstance(carry, (tuple, list)) else ""))
    for name, a in zip(("c", "h"), carry):
        if tuple(np.shape(a)) != (batch, RNN_SIZE):
            raise ValueError(f"{what} {name} must have shape ({batch}, {RNN_SIZE}), got {tuple(np.shape(a))}")
    return tuple(carry)


def _check_inputs(maps, vectors, lead: int) -> None:
    """``lead`` leading axes: 1 = (B,), 2 = (B, T)."""
    ms, vs = tuple(np.shape(maps)), tuple(np.shape(vectors))
    axes = "(B, " if lead == 1 else "(B, T, "
    want_m = (NUM_CHANNELS, OBS_SIZE, OBS_SIZE)
    if len(ms) != lead + 3 or ms[lead:] != want_m:
        raise ValueError(f"maps must have shape {axes}{NUM_CHANNELS}, {OBS_SIZE}, {OBS_SIZE}) (channels first), got {ms}")
    if len(vs) != lead + 1 or vs[lead] != VECTOR_SIZE:
        raise ValueError(f"vectors must have shape {axes}{VECTOR_SIZE}), got {vs}")
    if ms[:lead] != vs[:lead]:
        raise ValueError(f"maps {ms} and vectors {vs} disagree on the leading axes")


def param_shapes() -> dict:
    """The expected param tree as nested dicts of shape tuples (no computation)."""
    maps = jax.ShapeDtypeStruct((1, NUM_CHANNELS, OBS_SIZE, OBS_SIZE), jnp.float32)
    vec = jax.ShapeDtypeStruct((1, VECTOR_SIZE), jnp.float32)
    carry = (jax.ShapeDtypeStruct((1, RNN_SIZE), jnp.float32),) * 2
    tree = jax.eval_shape(make_module().init, jax.random.PRNGKey(0), maps, vec, carry)["params"]
    return jax.tree_util.tree_map(lambda s: tuple(s.shape), tree)


@functools.lru_cache(maxsize=1)
def _flat_shapes() -> dict:
    return _flat(param_shapes())


def check_params(params) -> None:
    """ValueError naming every missing key, unexpected key, mis-shaped or non-float leaf of ``params``.

    Shapes only, so it works on tracers too (called by :func:`network_apply` at trace time).
    """
    if not (isinstance(params, dict) or hasattr(params, "items")):
        raise ValueError(f"PRIMAL2 params must be a nested dict of arrays, got {type(params).__name__}")
    flat = _flat(params)
    raise_on_shape_diff(_flat_shapes(), {k: tuple(np.shape(v)) for k, v in flat.items()},
                        "params do not match the PRIMAL2 network")
    bad = sorted(k for k, v in flat.items() if not jnp.issubdtype(jnp.result_type(v), jnp.floating))
    if bad:
        raise ValueError(f"PRIMAL2 params with non-float dtype: {bad}")


def num_params(params) -> int:
    return int(sum(np.prod(np.shape(v)) for v in jax.tree_util.tree_leaves(params)))


def init_params(key) -> dict:
    """Random params with the official initialisers (``Ray_ACNet.py``). Returns the param tree without
    the ``{'params': ...}`` wrapper, i.e. what :func:`network_apply` takes."""
    maps = jnp.zeros((1, NUM_CHANNELS, OBS_SIZE, OBS_SIZE), jnp.float32)
    vec = jnp.zeros((1, VECTOR_SIZE), jnp.float32)
    return _jitted_init()(key, maps, vec, zero_carry(1))["params"]


@functools.lru_cache(maxsize=1)
def _jitted_init():
    return jax.jit(make_module().init)  # one compile per process, not per call


def zero_carry(batch: int) -> tuple:
    """The LSTM state at episode start: ``(c, h)`` zeros, each ``(batch, 512)`` float32."""
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 0:
        raise ValueError(f"batch must be a non-negative int, got {batch!r}")
    z = jnp.zeros((int(batch), RNN_SIZE), jnp.float32)
    return (z, z)


# ---- public forward passes ----

@functools.partial(jax.jit, static_argnames=("dtype",))
def network_apply(params, maps, vectors, carry, *, dtype: str = "float32"):
    """One step for a batch of agents, each with its own LSTM state (the official tester's protocol).

    Args:
      params: param tree (``init_params`` / ``load_checkpoint``).
      maps: (B, 11, 11, 11) channels first; vectors: (B, 3) ``[dx, dy, mag]``.
      carry: ``(c, h)`` each (B, 512) float32; ``zero_carry(B)`` at episode start.
      dtype: 'float32' (HIGHEST precision, for parity/inference) or 'bfloat16' (bf16 operands, f32
        accumulation).
    Returns:
      ``(logits (B, 5) float32 in PRIMAL2's action order, value (B,) float32, carry)``.
    """
    check_params(params)
    _check_inputs(maps, vectors, 1)
    carry = _check_carry(carry, np.shape(maps)[0])
    return make_module(_dtype_name(dtype)).apply({"params": params}, maps, vectors, carry)


def network_apply_sequence(params, maps, vectors, carry, reset=None, *, dtype: str = "float32",
                           return_h3: bool = False):
    """T consecutive steps per sequence, for training with truncated BPTT.

    The trunk and the input half of the LSTM run on all B*T observations at once; a ``lax.scan`` over T
    carries the LSTM state. Equal to T successive :func:`network_apply` calls (up to float rounding).

    Args:
      maps: (B, T, 11, 11, 11); vectors: (B, T, 3); carry: ``(c, h)`` each (B, 512), the state before
        step 0 (e.g. the final carry of the previous chunk, or ``zero_carry(B)``).
      reset: optional (B, T) bool; where True the carry is zeroed *before* that step (an episode
        starts there), so one row may hold the end of one episode and the start of the next.
      return_h3: also return the trunk output (B, T, 512) (debugging / parity tests).
    Returns:
      ``(logits (B, T, 5), value (B, T), final carry)`` (+ ``h3`` if ``return_h3``).
    """
    check_params(params)
    _check_inputs(maps, vectors, 2)
    b, t = np.shape(maps)[:2]
    carry = _check_carry(carry, b)
    if reset is not None and tuple(np.shape(reset)) != (b, t):
        raise ValueError(f"reset must have shape (B, T) = ({b}, {t}), got {tuple(np.shape(reset))}")
    # reset=None becomes all-False, so both forms share one compiled function
    reset = jnp.zeros((b, t), bool) if reset is None else jnp.asarray(reset, bool)
    return _apply_sequence(params, maps, vectors, carry, reset, dtype=_dtype_name(dtype), return_h3=return_h3)


@functools.partial(jax.jit, static_argnames=("dtype", "return_h3"))
def _apply_sequence(params, maps, vectors, carry, reset, *, dtype, return_h3):
    b, t = np.shape(maps)[:2]
    module = make_module(dtype)
    variables = {"params": params}
    flat_maps = jnp.reshape(maps, (b * t, NUM_CHANNELS, OBS_SIZE, OBS_SIZE))
    flat_vec = jnp.reshape(vectors, (b * t, VECTOR_SIZE))
    h3 = module.apply(variables, flat_maps, flat_vec, method=Primal2Net.trunk)
    xz = module.apply(variables, h3, method=Primal2Net.project).reshape(b, t, 4 * RNN_SIZE)
    keep = ~reset

    def body(carry, inp):
        xz_t, keep_t = inp
        c, h = carry
        carry = (jnp.where(keep_t[:, None], c, 0.0), jnp.where(keep_t[:, None], h, 0.0))
        carry = module.apply(variables, carry, xz_t, method=Primal2Net.step)
        return carry, carry[1]

    carry, hs = lax.scan(body, carry, (jnp.swapaxes(xz, 0, 1), jnp.swapaxes(keep, 0, 1)))
    hs = jnp.swapaxes(hs, 0, 1)  # (B, T, 512)
    logits, value = module.apply(variables, hs, method=Primal2Net.heads)
    if return_h3:
        return logits, value, carry, h3.reshape(b, t, RNN_SIZE)
    return logits, value, carry


@functools.partial(jax.jit, static_argnames=("dtype",))
def network_trunk(params, maps, vectors, *, dtype: str = "float32"):
    """The trunk output ``h3`` (B, 512) fed to the LSTM (for parity tests and debugging)."""
    check_params(params)
    _check_inputs(maps, vectors, 1)
    return make_module(_dtype_name(dtype)).apply({"params": params}, maps, vectors, method=Primal2Net.trunk)
