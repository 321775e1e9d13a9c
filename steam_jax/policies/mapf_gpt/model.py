"""MAPF-GPT transformer in Flax linen: exactly the official nanoGPT-style network.

Architecture (MAPF-GPT, Andreychuk et al. 2025: ``gpt/model.py`` of github.com/CognitiveAISystems/MAPF-GPT;
docs/mapf_gpt.md):

* ``x = wte[tokens] + wpe[0..255]`` (learned absolute positions over 256 slots);
* ``n_layer`` pre-LN blocks ``x += attn(ln_1(x)); x += mlp(ln_2(x))``;
* attention: one fused bias-free projection d -> 3d split into q, k, v (in that order), head ``h``
  uses channels ``[h*hd, (h+1)*hd)``, scale ``1/sqrt(hd)``, softmax, **non-causal and no padding
  mask** (pad tokens are attended to), bias-free ``c_proj``;
* MLP: d -> 4d, exact (erf) GELU, 4d -> d, no biases;
* LayerNorm eps 1e-5, scale only;
* ``ln_f`` then the output head **tied** to the token embedding; logits are read at the last
  position only and the first 5 of the 67 logits are the actions 0..4.

Only position 255 feeds the output, so the last block computes its query, attention output and MLP
for that position alone, with the key and value projections folded into the query and the
probabilities (:func:`_attend_last`): the same function up to float rounding, and ~1/n_layer less
work. Attention runs head-major with the scale on
q and the softmax normalised after ``p @ v`` (:func:`_attend`): the same math, ~2x faster on XLA:CPU
than the head-interleaved form it replaced; float32 logits stay within 1e-5 of the official model.

Layer 0's input is ``wte[token] + wpe[position]``, so its q, k, v are rows of a (position, token)
table (:func:`qkv0_table`, 256 x 67 rows). Batches of at least 134 sequences read them from it
instead of running layer 0's LayerNorm and qkv matmul; inside a rollout XLA hoists the table out of
the step loop, since the params do not change.

Public entry point: :func:`apply` ``(config, params, tokens (B, 256) int32) -> (B, 67) float32``, which
splits large batches into chunks inside the jitted function (``lax.map`` over chunks, the batch padded
to a multiple of the chunk) so 10k+ sequences never build one giant attention tensor.

``dtype='bfloat16'`` has two implementations (``bf16_dot``, static); docs/cpu_stack.md has the
measurements (experiments/bench/network.py):

* ``'f32-out'`` (the default): every matmul is bf16 x bf16 -> float32 (``preferred_element_type``);
  activations, LayerNorm, softmax and GELU stay float32, only the dot operands are rounded to bf16.
  The backward pass (custom VJP) rounds the cotangent to bf16 too, so the gradient matmuls are also
  bf16 x bf16 -> float32 (JAX's own transpose would multiply the float32 cotangent by a bf16
  operand). XLA:CPU in jaxlib 0.10 runs these dots several times faster than float32 on AMX /
  AVX512-BF16 (through XNNPACK: ``--xla_cpu_use_xnnpack=false`` loses most of the gain).
  jaxlib 0.7.1's XLA:CPU has no fast bf16 x bf16 -> f32 dot (its forward runs at or below the
  float32 rate, so float32 is the fast inference there), yet its train step is still the fastest
  of the three forms. On an AVX2-only CPU (no AVX512-BF16 / AMX) bf16 is slower than float32.
  Every dot is written as a canonical (batched) matmul: both XLA:CPU versions reject some other
  bf16 x bf16 -> f32 layouts at run time.
* ``'bf16-out'``: the dots take and give bf16 (flax ``Dense(dtype=bfloat16)``): the earlier form,
  kept selectable; slower than 'f32-out' on both stacks.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

VOCAB_SIZE = 67
BLOCK_SIZE = 256
NUM_ACTIONS = 5
#: ``chunk_size=None`` picks this per backend: small chunks keep one chunk's attention tensor
#: (chunk x heads x 256 x 256 floats) cache-friendly on CPU (4-8 beat 16-64 by 3-13 % at the 2M and 6M
#: shapes, experiments/results/mapf_gpt.md); accelerators want large batches.
DEFAULT_CHUNK_SIZE = None
_AUTO_CHUNK = {"cpu": 8}
_AUTO_CHUNK_ACCEL = 512


BF16_DOTS = ("f32-out", "bf16-out")


def resolve_bf16_dot(bf16_dot=None) -> str:
    """``None`` -> ``'f32-out'`` (the faster form on every stack measured); else validate."""
    if bf16_dot is None:
        return "f32-out"
    if bf16_dot not in BF16_DOTS:
        raise ValueError(f"bf16_dot must be one of {BF16_DOTS} or None (auto), got {bf16_dot!r}")
    return bf16_dot


def resolve_chunk_size(chunk_size=None) -> int:
    """``None`` -> 8 on CPU, 512 on GPU/TPU; otherwise validate a positive int."""
    if chunk_size is None:
        return _AUTO_CHUNK.get(jax.default_backend(), _AUTO_CHUNK_ACCEL)
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size <= 0:
        raise ValueError(f"chunk_size must be a positive int or None (auto), got {chunk_size!r}")
    return int(chunk_size)


@dataclasses.dataclass(frozen=True)
class GPTConfig:
    """Static (hashable) model configuration. ``vocab_size``/``block_size`` are fixed by the tokenizer."""

    n_layer: int
    n_head: int
    n_embd: int
    vocab_size: int = VOCAB_SIZE
    block_size: int = BLOCK_SIZE

    def __post_init__(self):
        for name in ("n_layer", "n_head", "n_embd", "vocab_size", "block_size"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"GPTConfig.{name} must be a positive int, got {v!r}")
        if self.n_embd % self.n_head:
            raise ValueError(f"GPTConfig: n_embd={self.n_embd} is not divisible by n_head={self.n_head}")
        if self.vocab_size < NUM_ACTIONS:
            raise ValueError(f"GPTConfig: vocab_size={self.vocab_size} < {NUM_ACTIONS} actions")

    @property
    def head_dim(self) -> int:
        return self.n_embd // self.n_head

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "GPTConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"GPTConfig: unknown keys {sorted(unknown)}")
        return cls(**{k: int(v) for k, v in d.items()})

    def num_params(self) -> int:
        """Unique parameters (the tied head counted once)."""
        d = self.n_embd
        per_block = 2 * d + 3 * d * d + d * d + 4 * d * d + 4 * d * d
        return self.vocab_size * d + self.block_size * d + self.n_layer * per_block + d


#: The official model sizes (MAPF-GPT-2M / 6M / 85M).
CONFIGS = {
    "2M": GPTConfig(n_layer=5, n_head=5, n_embd=160),
    "6M": GPTConfig(n_layer=8, n_head=8, n_embd=256),
    "85M": GPTConfig(n_layer=12, n_head=12, n_embd=768),
}


def get_config(name_or_config: Any) -> GPTConfig:
    """``'2M' | '6M' | '85M'``, a ``GPTConfig`` or a dict with n_layer/n_head/n_embd -> ``GPTConfig``."""
    if isinstance(name_or_config, GPTConfig):
        return name_or_config
    if isinstance(name_or_config, str):
        if name_or_config not in CONFIGS:
            raise ValueError(f"unknown MAPF-GPT config {name_or_config!r}; known: {sorted(CONFIGS)}")
        return CONFIGS[name_or_config]
    if isinstance(name_or_config, dict):
        return GPTConfig.from_dict(name_or_config)
    raise ValueError(f"cannot make a GPTConfig from {type(name_or_config).__name__}")


def _ln(name):
    # torch LayerNorm(bias=False): eps 1e-5, scale only; statistics in float32.
    return nn.LayerNorm(epsilon=1e-5, use_bias=False, name=name, dtype=jnp.float32)


def _grad_specs(spec):
    ins, out = spec.split("->")
    a, b = ins.split(",")
    return f"{out},{b}->{a}", f"{a},{out}->{b}"


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _einsum_bf16_f32(spec, a, b):
    """``einsum(spec, a, b)`` with bf16 operands and a float32 product.

    Only for canonical (batched) matmul specs: leading batch dims shared by both operands, one free
    and one contracted dim per operand, e.g. ``zmk,zkn->zmn``, ``mk,nk->mn``; their gradient specs
    are canonical too. XLA:CPU (jaxlib 0.7.1 and 0.10.2) rejects some other bf16 x bf16 -> f32 dot
    layouts at run time ("Unsupported element type for DotThunk"), e.g. ``bqhc,bhqk->bkhc``.
    """
    return jnp.einsum(spec, a.astype(jnp.bfloat16), b.astype(jnp.bfloat16), preferred_element_type=jnp.float32)


def _einsum_bf16_f32_fwd(spec, a, b):
    a16, b16 = a.astype(jnp.bfloat16), b.astype(jnp.bfloat16)
    out = jnp.einsum(spec, a16, b16, preferred_element_type=jnp.float32)
    # zero-size arrays carry the primal dtypes (residuals must be arrays)
    return out, (a16, b16, jnp.zeros((0,), a.dtype), jnp.zeros((0,), b.dtype))


def _einsum_bf16_f32_bwd(spec, res, g):
    a16, b16, a_dt, b_dt = res
    ga, gb = _grad_specs(spec)
    g16 = g.astype(jnp.bfloat16)
    da = jnp.einsum(ga, g16, b16, preferred_element_type=jnp.float32).astype(a_dt.dtype)
    db = jnp.einsum(gb, a16, g16, preferred_element_type=jnp.float32).astype(b_dt.dtype)
    return da, db


_einsum_bf16_f32.defvjp(_einsum_bf16_f32_fwd, _einsum_bf16_f32_bwd)


class _DenseF32Out(nn.Module):
    """Bias-free Dense (same ``kernel`` param as ``nn.Dense``) as a bf16 x bf16 -> float32 matmul."""

    features: int
    std: float

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", nn.initializers.normal(stddev=self.std), (x.shape[-1], self.features),
                            jnp.float32)
        y = _einsum_bf16_f32("mk,kn->mn", x.reshape(-1, x.shape[-1]), kernel)  # 2-D: a canonical dot
        return y.reshape(*x.shape[:-1], self.features)


def _dense(features, name, dtype, std, f32_out=False):
    if f32_out:
        return _DenseF32Out(features, std, name=name)
    return nn.Dense(features, use_bias=False, name=name, dtype=dtype,
                    kernel_init=nn.initializers.normal(stddev=std))


def _attend(q, k, v, dot, act):
    """Softmax attention on head-major ``(b, h, t, c)`` q, k, v; -> ``(b, h, tq, c)`` float32.

    Every matmul is a canonical batched dot (``dot(spec, a, b)``): XLA:CPU runs the head-interleaved
    layout ``bqhc,bkhc->bhqk`` 1.6x slower at the 2M shape (experiments/results/mapf_gpt.md), and
    both jaxlibs reject some bf16 x bf16 -> f32 forms of it. Two cheaper rewrites of the same math:
    the ``1/sqrt(hd)`` scale goes on q (``tq x hd`` products instead of ``tq x t``), and the softmax
    is normalised after ``p @ v`` (``tq x hd`` divisions instead of ``tq x t``). ``act``: the dtype
    handed to the second dot (the scores' exponentials are float32).
    """
    s = dot("zyqc,zykc->zyqk", q * (1.0 / math.sqrt(q.shape[-1])), k).astype(jnp.float32)
    e = jnp.exp(s - lax.stop_gradient(s.max(axis=-1, keepdims=True)))
    y = dot("zyqk,zykc->zyqc", e.astype(act), v).astype(jnp.float32)
    return y / e.sum(axis=-1, keepdims=True)


def _attend_last(h, w, n_head, dot, act):
    """Attention of the last position alone, with the key and value projections folded into the query
    and the probabilities: ``h`` (b, t, d) the normalised block input, ``w`` (d, 3d) the fused qkv kernel
    -> (b, 1, d) float32, head h in channels ``[h*hd, (h+1)*hd)``.

    The same function as projecting all t keys and values (``q.k_j = (W_k q).h_j``, ``sum_j p_j v_j =
    W_v^T sum_j p_j h_j``) without the (t, d) x (d, 2d) projection: the final block then costs ~3 % of
    the 2M forward's FLOPs less. Every dot is canonical (see :func:`_attend`).
    """
    b, t, d = h.shape
    hd = d // n_head

    def heads(wx):  # (d, d) -> (n_head, d, hd): head h's columns
        return wx.reshape(d, n_head, hd).transpose(1, 0, 2)

    q = dot("mk,kn->mn", h[:, -1], w[:, :d]).astype(jnp.float32) * (1.0 / math.sqrt(hd))
    q = q.reshape(b, n_head, hd).transpose(1, 0, 2).astype(act)  # (heads, b, hd)
    u = dot("zyc,zjc->zyj", q, heads(w[:, d:2 * d])).transpose(1, 0, 2).astype(act)  # (b, heads, d): W_k q
    s = dot("zyj,zkj->zyk", u, h).astype(jnp.float32)  # (b, heads, t)
    e = jnp.exp(s - lax.stop_gradient(s.max(axis=-1, keepdims=True)))
    g = dot("zyk,zkj->zyj", e.astype(act), h).transpose(1, 0, 2).astype(act)  # (heads, b, d): sum_j e_j h_j
    y = dot("zyj,zjc->zyc", g, heads(w[:, 2 * d:])).transpose(1, 0, 2).astype(jnp.float32)  # (b, heads, hd)
    return (y / e.sum(axis=-1, keepdims=True)).reshape(b, 1, d)


def _plain_einsum(spec, a, b):
    return jnp.einsum(spec, a, b)


class _Kernel(nn.Module):
    """A bias-free Dense layer's ``kernel`` param alone (same name, shape and init as ``nn.Dense``'s)."""

    shape: tuple
    std: float

    @nn.compact
    def __call__(self):
        return self.param("kernel", nn.initializers.normal(stddev=self.std), self.shape, jnp.float32)


class _Attention(nn.Module):
    """Fused-qkv, bias-free, non-causal, unmasked multi-head self-attention (torch ``attn``)."""

    config: GPTConfig
    dtype: Any
    last_only: bool
    f32_out: bool = False  # bf16 x bf16 -> f32 matmuls (bf16_dot='f32-out'); activations stay f32

    @nn.compact
    def __call__(self, h, qkv=None):  # h (B, T, d) in compute dtype (float32 when f32_out)
        cfg = self.config
        d, nh, hd = cfg.n_embd, cfg.n_head, cfg.head_dim
        b, t, _ = h.shape
        f32o = self.f32_out
        act = jnp.float32 if f32o else self.dtype
        dot = _einsum_bf16_f32 if f32o else _plain_einsum
        if self.last_only:
            w = _Kernel((d, 3 * d), 0.02, name="c_attn")()  # the same param as the Dense below
            y = _attend_last(h, w if f32o else w.astype(self.dtype), nh, dot, act).astype(act)
        else:
            if qkv is None:  # else given: layer 0's rows of the (position, token) table, qkv0_table
                qkv = _dense(3 * d, "c_attn", self.dtype, 0.02, f32o)(h)  # Flax kernel (d, 3d) = torch weight.T
            qkv = qkv.reshape(b, t, 3, nh, hd)  # q, k, v in that order; head h = channels [h*hd, (h+1)*hd)
            q, k, v = (qkv[:, :, i].transpose(0, 2, 1, 3) for i in range(3))  # head-major
            y = _attend(q, k, v, dot, act)
            y = y.transpose(0, 2, 1, 3).reshape(b, t, d).astype(act)
        return _dense(d, "c_proj", self.dtype, 0.02 / math.sqrt(2 * cfg.n_layer), f32o)(y)


class Block(nn.Module):
    """Pre-LN block ``x += attn(ln_1(x)); x += mlp(ln_2(x))``; residual stream kept in float32."""

    config: GPTConfig
    dtype: Any = jnp.float32
    last_only: bool = False  # the final block: only the last position is needed downstream
    f32_out: bool = False

    @nn.compact
    def __call__(self, x, qkv=None):  # x (B, T, d) float32; qkv: this block's ln_1 + c_attn, if known
        cfg = self.config
        act = jnp.float32 if self.f32_out else self.dtype  # dtype of the matmul inputs handed over
        a = _Attention(cfg, self.dtype, self.last_only, self.f32_out, name="attn")(_ln("ln_1")(x).astype(act), qkv)
        if self.last_only:
            x = x[:, -1:]
        x = x + a.astype(jnp.float32)
        m = _Mlp(cfg.n_embd, self.dtype, 0.02 / math.sqrt(2 * cfg.n_layer), self.f32_out, name="mlp")
        return x + m(_ln("ln_2")(x).astype(act)).astype(jnp.float32)


def _gelu(x):
    """Exact (erf) GELU in torch's own form ``x/2 (1 + erf(x/sqrt 2))``; ``jax.nn.gelu``'s erfc form
    is the same function within float32 rounding and 2.6x slower on XLA:CPU."""
    return x * 0.5 * (1.0 + lax.erf(x * (1.0 / math.sqrt(2.0))))


class _Mlp(nn.Module):
    d: int
    dtype: Any
    std_proj: float
    f32_out: bool = False

    @nn.compact
    def __call__(self, h):
        h = _dense(4 * self.d, "c_fc", self.dtype, 0.02, self.f32_out)(h)
        h = _gelu(h)
        return _dense(self.d, "c_proj", self.dtype, self.std_proj, self.f32_out)(h)


class MapfGPT(nn.Module):
    """tokens (B, 256) int32 -> logits (B, vocab) float32 at the last position.

    ``qkv0``: optionally :func:`qkv0_table` of the same params, from which layer 0 reads its q, k, v
    instead of computing them.
    """

    config: GPTConfig
    dtype: Any = jnp.float32
    #: only read when dtype is bfloat16: 'f32-out' or 'bf16-out' (resolved, see resolve_bf16_dot)
    bf16_dot: str = "bf16-out"

    @nn.compact
    def __call__(self, tokens, qkv0=None):
        cfg = self.config
        init = nn.initializers.normal(stddev=0.02)
        wte = nn.Embed(cfg.vocab_size, cfg.n_embd, name="wte", embedding_init=init)
        wpe = self.param("wpe", init, (cfg.block_size, cfg.n_embd), jnp.float32)
        t = tokens.shape[-1]
        x = wte(tokens).astype(jnp.float32) + wpe[None, :t]
        f32o = self.dtype == jnp.bfloat16 and self.bf16_dot == "f32-out"
        for i in range(cfg.n_layer):
            qkv = None
            if i == 0 and qkv0 is not None and cfg.n_layer > 1:
                qkv = qkv0[jnp.arange(t) * cfg.vocab_size + tokens]  # rows (position, token)
            x = Block(cfg, self.dtype, last_only=(i == cfg.n_layer - 1), f32_out=f32o, name=f"h_{i}")(x, qkv)
        x = _ln("ln_f")(x[:, -1])  # (B, d)
        # Tied head: logits = x @ wte^T.
        if f32o:
            return _einsum_bf16_f32("bd,vd->bv", x, wte.embedding)
        emb = wte.embedding.astype(self.dtype)
        return jnp.einsum("bd,vd->bv", x.astype(self.dtype), emb).astype(jnp.float32)


_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def _dtype(dtype) -> Any:
    if dtype is None:
        return jnp.float32
    name = jnp.dtype(dtype).name if not isinstance(dtype, str) else dtype
    if name not in _DTYPES:
        raise ValueError(f"compute dtype must be 'float32' or 'bfloat16', got {dtype!r}")
    return _DTYPES[name]


def make_module(config: GPTConfig, dtype="float32", bf16_dot: str | None = None) -> MapfGPT:
    """The linen module; ``dtype='bfloat16'`` runs matmuls in bf16 (params, LayerNorm, softmax and the
    residual stream stay float32) in the form ``bf16_dot`` (None: this stack's fast one)."""
    return MapfGPT(get_config(config), dtype=_dtype(dtype), bf16_dot=resolve_bf16_dot(bf16_dot))


def init_params(config, key) -> dict:
    """Random params with the official init: N(0, 0.02) for embeddings/Linear weights,
    N(0, 0.02/sqrt(2*n_layer)) for the two ``c_proj`` per block, LayerNorm scales 1.

    Returns the ``{'params': ...}``-free param tree (what :func:`apply` takes).
    """
    cfg = get_config(config)
    tokens = jnp.zeros((1, cfg.block_size), jnp.int32)
    return jax.jit(make_module(cfg).init)(key, tokens)["params"]


def param_shapes(config) -> dict:
    """Expected param tree of ``config`` as nested dicts of shape tuples (no computation)."""
    cfg = get_config(config)
    tokens = jax.ShapeDtypeStruct((1, cfg.block_size), jnp.int32)
    tree = jax.eval_shape(make_module(cfg).init, jax.random.PRNGKey(0), tokens)["params"]
    return jax.tree_util.tree_map(lambda s: tuple(s.shape), tree)


def _flat(tree, prefix=""):
    out = {}
    if isinstance(tree, dict) or hasattr(tree, "items"):
        for k, v in tree.items():
            out.update(_flat(v, f"{prefix}{k}/"))
    else:
        out[prefix[:-1]] = tree
    return out


def raise_on_shape_diff(want: dict, got: dict, title: str, ignorable=frozenset()) -> None:
    """ValueError listing missing keys, unexpected keys and shape mismatches between name->shape maps."""
    missing = sorted(set(want) - set(got))
    unexpected = sorted(set(got) - set(want) - set(ignorable))
    bad = sorted(f"{k}: expected {want[k]}, got {got[k]}" for k in set(want) & set(got) if want[k] != got[k])
    if missing or unexpected or bad:
        parts = [title]
        if missing:
            parts.append(f"missing keys: {missing}")
        if unexpected:
            parts.append(f"unexpected keys: {unexpected}")
        if bad:
            parts.append(f"shape mismatches: {bad}")
        raise ValueError("; ".join(parts))


def check_params(config, params) -> None:
    """Raise ValueError if ``params`` does not match ``config`` (missing / unexpected entries, shapes).

    Host-side; call before jitting. Leaves may be numpy or jax arrays.
    """
    cfg = get_config(config)
    want = _flat(param_shapes(cfg))
    try:
        got = {k: tuple(np.shape(v)) for k, v in _flat(params).items()}
    except Exception as e:  # pragma: no cover - exotic containers
        raise ValueError(f"params is not a nested dict of arrays: {e}") from e
    raise_on_shape_diff(want, got, f"params do not match config {cfg}")
    for k, v in _flat(params).items():
        if not jnp.issubdtype(jnp.result_type(v), jnp.floating):
            raise ValueError(f"param {k} has non-float dtype {jnp.result_type(v)}")


def check_tokens(tokens, block_size: int = BLOCK_SIZE, vocab_size: int = VOCAB_SIZE) -> None:
    """Host-side check of a token batch: (B, block_size) integers in [0, vocab_size).

    Shape and dtype are checked for any array (also tracers); values only for concrete arrays.
    """
    shape = np.shape(tokens)
    if len(shape) != 2:
        raise ValueError(f"tokens must have shape (B, {block_size}), got {shape}")
    if shape[1] != block_size:
        raise ValueError(f"tokens must have sequence length {block_size}, got {shape[1]} (shape {shape})")
    dt = tokens.dtype if hasattr(tokens, "dtype") else np.asarray(tokens).dtype
    if not jnp.issubdtype(dt, jnp.integer):
        raise ValueError(f"tokens must be integers, got dtype {dt}")
    if isinstance(tokens, jax.core.Tracer):
        return
    arr = np.asarray(tokens)
    if arr.size and (arr.min() < 0 or arr.max() >= vocab_size):
        bad = np.argwhere((arr < 0) | (arr >= vocab_size))
        r, c = bad[0]
        raise ValueError(
            f"token ids must lie in 0..{vocab_size - 1}; found {int(arr[r, c])} at [{r}, {c}] "
            f"({len(bad)} out-of-range ids, range seen {int(arr.min())}..{int(arr.max())})")


def qkv0_table(module: MapfGPT, params) -> jax.Array:
    """Layer 0's ``c_attn(ln_1(wte[token] + wpe[position]))`` for every (position, token) pair:
    ``(block_size * vocab_size, 3 n_embd)``, row ``position * vocab_size + token``.

    Layer 0's input depends on the token and its position alone, so its q, k, v are rows of this
    table, computed with the module's own LayerNorm and dense layer (the same values).
    """
    cfg = module.config
    f32o = module.dtype == jnp.bfloat16 and module.bf16_dot == "f32-out"
    act = jnp.float32 if f32o else module.dtype
    x = params["wte"]["embedding"][None, :, :].astype(jnp.float32) + params["wpe"][:, None, :]  # (T, V, d)
    h = _ln("ln_1").apply({"params": params["h_0"]["ln_1"]}, x).astype(act)
    dense = _dense(3 * cfg.n_embd, "c_attn", module.dtype, 0.02, f32o)
    return dense.apply({"params": params["h_0"]["attn"]["c_attn"]}, h.reshape(-1, cfg.n_embd))


def _uses_qkv0_table(config: GPTConfig, batch: int) -> bool:
    """The table costs ``vocab_size`` sequences' worth of layer-0 work per call and saves layer 0's
    LayerNorm, qkv matmul and their layout per sequence: from ``2 * vocab_size`` sequences it pays
    within one call. Inside a rollout XLA hoists it out of the step loop (the params are loop
    invariant), so there it is computed once (experiments/results/mapf_gpt.md)."""
    return config.n_layer > 1 and batch >= 2 * config.vocab_size


def _forward_chunked(module, params, tokens, chunk_size: int):
    """(B, T) -> (B, V) float32, running at most ``chunk_size`` sequences at a time."""
    b = tokens.shape[0]
    table = qkv0_table(module, params) if _uses_qkv0_table(module.config, b) else None
    if b <= chunk_size:
        return module.apply({"params": params}, tokens, table)
    n_chunks = -(-b // chunk_size)
    pad = n_chunks * chunk_size - b
    # Pad with the pad token; padded rows are dropped after the map.
    tok = jnp.pad(tokens, ((0, pad), (0, 0)), constant_values=VOCAB_SIZE - 1)
    tok = tok.reshape(n_chunks, chunk_size, tokens.shape[1])
    out = lax.map(lambda t: module.apply({"params": params}, t, table), tok)
    return out.reshape(n_chunks * chunk_size, -1)[:b]


@functools.partial(jax.jit, static_argnames=("config", "chunk_size", "dtype", "bf16_dot"))
def _apply_jit(config, params, tokens, chunk_size, dtype, bf16_dot):
    module = MapfGPT(config, dtype=_DTYPES[dtype], bf16_dot=bf16_dot)
    return _forward_chunked(module, params, tokens.astype(jnp.int32), chunk_size)


def apply(config, params, tokens, *, chunk_size: int | None = DEFAULT_CHUNK_SIZE, dtype: str = "float32",
          bf16_dot: str | None = None):
    """Logits at the last position.

    Args:
      config: ``GPTConfig`` or a name ('2M', '6M', '85M').
      params: param tree (from :func:`init_params`, :func:`load_checkpoint` or the converter).
      tokens: (B, 256) int32 ids in 0..66 (checked host-side when concrete).
      chunk_size: static; batches larger than this run as ``ceil(B/chunk)`` chunks in ``lax.map``
        (None: 8 on CPU, 512 on accelerators).
      dtype: 'float32' (default) or 'bfloat16' matmul compute.
      bf16_dot: static; 'f32-out', 'bf16-out' or None (this stack's fast form; see the module docstring).
    Returns:
      (B, 67) float32 logits; the actions are ``logits[:, :5]``.
    """
    cfg = get_config(config)
    check_tokens(tokens, cfg.block_size, cfg.vocab_size)
    chunk = resolve_chunk_size(chunk_size)
    return _apply_jit(cfg, params, jnp.asarray(tokens), chunk, jnp.dtype(_dtype(dtype)).name,
                      resolve_bf16_dot(bf16_dot))


def action_logits(config, params, tokens, *, chunk_size: int | None = DEFAULT_CHUNK_SIZE, dtype: str = "float32",
                  bf16_dot: str | None = None):
    """(B, 256) -> (B, 5): the action part of :func:`apply` (what the official ``act`` samples from)."""
    return apply(config, params, tokens, chunk_size=chunk_size, dtype=dtype, bf16_dot=bf16_dot)[:, :NUM_ACTIONS]


def make_batched_forward(config, *, chunk_size: int | None = DEFAULT_CHUNK_SIZE, dtype: str = "float32",
                         bf16_dot: str | None = None):
    """A jittable ``f(params, tokens (B, 256)) -> (B, 67)`` whose vmap rule merges the vmapped axes into
    the sequence batch before chunking.

    Plain ``vmap`` of a ``lax.map`` would run every chunk for all vmapped episodes at once (E x chunk
    sequences per step), which defeats the memory bound; this rule flattens (E, B, 256) to
    (E*B, 256) and chunks that. Params must not be vmapped (else it falls back to a plain vmap).
    Inference only (custom_vmap functions are not differentiable); training uses :func:`apply`.
    """
    cfg = get_config(config)
    module = make_module(cfg, dtype, bf16_dot)
    chunk = resolve_chunk_size(chunk_size)

    def plain(params, tokens):
        return _forward_chunked(module, params, tokens.astype(jnp.int32), chunk)

    @jax.custom_batching.custom_vmap
    def fwd(params, tokens):
        return plain(params, tokens)

    @fwd.def_vmap
    def _rule(axis_size, in_batched, params, tokens):
        p_batched = any(jax.tree_util.tree_leaves(in_batched[0]))
        if p_batched or not in_batched[1]:
            axes = (jax.tree_util.tree_map(lambda b: 0 if b else None, in_batched[0]),
                    0 if in_batched[1] else None)
            return jax.vmap(plain, in_axes=axes)(params, tokens), True
        e, b, t = tokens.shape
        out = fwd(params, tokens.reshape(e * b, t))
        return out.reshape(e, b, -1), True

    return fwd
