"""MAPF-GPT Flax model and policy. All weights here are RANDOM (official init); no trained checkpoint
is used. Architecture is checked against a float64 numpy restatement of the official model
(Andreychuk et al. 2025, github.com/CognitiveAISystems/MAPF-GPT)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erf

from steam_jax import cost2go
from steam_jax.policies.base import select_actions
from steam_jax.policies.mapf_gpt import (
    GPTConfig,
    apply,
    check_params,
    check_tokens,
    get_config,
    init_params,
    make_batched_forward,
    make_mapf_gpt_policy,
    param_shapes,
    tokenize,
)
from steam_jax.types import Observation

TINY = GPTConfig(n_layer=2, n_head=2, n_embd=16)


@pytest.fixture(scope="module", autouse=True)
def highest_precision():
    with jax.default_matmul_precision("highest"):
        yield


@pytest.fixture(scope="module")
def tiny_params():
    p = init_params(TINY, jax.random.PRNGKey(0))
    # Perturb LayerNorm scales (init = 1) so a missing/misplaced scale would show.
    return jax.tree_util.tree_map_with_path(
        lambda path, x: x * (1 + 0.3 * jax.random.normal(jax.random.PRNGKey(len(path)), x.shape))
        if "scale" in jax.tree_util.keystr(path) else x, p)


def np_forward(cfg, params, tokens, causal=False):
    """float64 numpy restatement of the official model: full sequence through every block, head at pos 255."""
    p = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), params)
    d, nh = cfg.n_embd, cfg.n_head
    hd = d // nh

    def ln(x, s):
        mu = x.mean(-1, keepdims=True)
        var = ((x - mu) ** 2).mean(-1, keepdims=True)
        return (x - mu) / np.sqrt(var + 1e-5) * s

    x = p["wte"]["embedding"][tokens] + p["wpe"][None, : tokens.shape[1]]
    b, t, _ = x.shape
    for i in range(cfg.n_layer):
        blk = p[f"h_{i}"]
        h = ln(x, blk["ln_1"]["scale"])
        qkv = h @ blk["attn"]["c_attn"]["kernel"]
        q, k, v = (qkv[..., j * d:(j + 1) * d].reshape(b, t, nh, hd).transpose(0, 2, 1, 3) for j in range(3))
        s = q @ k.transpose(0, 1, 3, 2) / np.sqrt(hd)  # no causal mask, no padding mask
        if causal:  # only for showing that the port is NOT causal
            s = np.where(np.tril(np.ones((t, t), bool)), s, -np.inf)
        s = np.exp(s - s.max(-1, keepdims=True))
        a = (s / s.sum(-1, keepdims=True)) @ v
        x = x + a.transpose(0, 2, 1, 3).reshape(b, t, d) @ blk["attn"]["c_proj"]["kernel"]
        h = ln(x, blk["ln_2"]["scale"]) @ blk["mlp"]["c_fc"]["kernel"]
        h = 0.5 * h * (1 + erf(h / np.sqrt(2)))
        x = x + h @ blk["mlp"]["c_proj"]["kernel"]
    x = ln(x, p["ln_f"]["scale"])
    return x[:, -1] @ p["wte"]["embedding"].T  # tied head


def rand_tokens(seed, b):
    return np.random.default_rng(seed).integers(0, 67, (b, 256)).astype(np.int32)


def test_named_configs_and_param_counts():
    expect = {"2M": (5, 5, 160, 1_589_440), "6M": (8, 8, 256, 6_378_496), "85M": (12, 12, 768, 85_201_920)}
    for name, (nl, nh, d, count) in expect.items():
        cfg = get_config(name)
        assert (cfg.n_layer, cfg.n_head, cfg.n_embd, cfg.vocab_size, cfg.block_size) == (nl, nh, d, 67, 256)
        shapes = jax.tree_util.tree_leaves(param_shapes(cfg), is_leaf=lambda s: isinstance(s, tuple))
        assert sum(int(np.prod(s)) for s in shapes) == count == cfg.num_params()
    assert get_config({"n_layer": 3, "n_head": 2, "n_embd": 8}) == GPTConfig(3, 2, 8)
    with pytest.raises(ValueError, match="unknown MAPF-GPT config"):
        get_config("7M")
    with pytest.raises(ValueError, match="not divisible"):
        GPTConfig(2, 3, 16)


def test_forward_matches_numpy_restatement(tiny_params):
    toks = rand_tokens(0, 4)
    got = np.asarray(apply(TINY, tiny_params, toks))
    want = np_forward(TINY, tiny_params, toks)
    assert got.shape == (4, 67) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=2e-5, rtol=0)


def test_last_block_attention_folds_the_key_and_value_projections():
    """``_attend_last`` (keys/values folded into q and p) = projecting every key and value, then
    attending from the last position (head h in channels [h*hd, (h+1)*hd))."""
    from steam_jax.policies.mapf_gpt import model as gpt

    b, t, d, nh = 3, 256, 24, 3
    kh, kw = jax.random.split(jax.random.PRNGKey(5))
    h = jax.random.normal(kh, (b, t, d))
    w = jax.random.normal(kw, (d, 3 * d)) * 0.3
    q, k, v = (jnp.einsum("btd,de->bte", h, w[:, i * d:(i + 1) * d]).reshape(b, t, nh, d // nh).transpose(0, 2, 1, 3)
               for i in range(3))
    want = gpt._attend(q[:, :, -1:], k, v, gpt._plain_einsum, jnp.float32).transpose(0, 2, 1, 3).reshape(b, 1, d)
    got = gpt._attend_last(h, w, nh, gpt._plain_einsum, jnp.float32)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5, rtol=1e-5)


def test_official_init_statistics():
    p = init_params(GPTConfig(n_layer=2, n_head=2, n_embd=128), jax.random.PRNGKey(1))
    assert np.std(np.asarray(p["h_0"]["attn"]["c_attn"]["kernel"])) == pytest.approx(0.02, rel=0.05)
    assert np.std(np.asarray(p["h_0"]["mlp"]["c_proj"]["kernel"])) == pytest.approx(0.02 / np.sqrt(4), rel=0.05)
    assert np.std(np.asarray(p["h_1"]["attn"]["c_proj"]["kernel"])) == pytest.approx(0.02 / np.sqrt(4), rel=0.05)
    assert np.std(np.asarray(p["wte"]["embedding"])) == pytest.approx(0.02, rel=0.1)
    assert (np.asarray(p["ln_f"]["scale"]) == 1).all()


def test_attention_is_non_causal_and_attends_to_padding(tiny_params):
    # Sharper weights (x5) so single-token effects are far above float noise.
    sharp = jax.tree_util.tree_map(lambda x: x * 5 if x.ndim == 2 else x, tiny_params)
    base = rand_tokens(1, 4)
    base[:, 200:] = 66
    out = np.asarray(apply(TINY, sharp, base))
    np.testing.assert_allclose(out, np_forward(TINY, sharp, base), atol=1e-4)
    assert np.abs(out - np_forward(TINY, sharp, base, causal=True)).max() > 1e-2
    pad = base.copy()
    pad[:, 251] = 10  # a pad slot: there is no padding mask, so it must matter
    assert np.abs(np.asarray(apply(TINY, sharp, pad)) - out).max() > 1e-3


def test_chunked_equals_monolithic_and_pads_remainder(tiny_params):
    toks = rand_tokens(2, 37)
    mono = np.asarray(apply(TINY, tiny_params, toks, chunk_size=64))
    for chunk in (8,):
        np.testing.assert_allclose(np.asarray(apply(TINY, tiny_params, toks, chunk_size=chunk)), mono, atol=1e-6)


def test_layer0_from_the_position_token_table(tiny_params):
    """A batch large enough for the layer-0 table gives the restatement's logits, and the table's rows
    are layer 0's ln_1 + c_attn of wte[token] + wpe[position]."""
    from steam_jax.policies.mapf_gpt import model as gpt

    toks = rand_tokens(7, 2 * TINY.vocab_size)
    assert gpt._uses_qkv0_table(TINY, toks.shape[0]) and not gpt._uses_qkv0_table(TINY, toks.shape[0] - 1)
    np.testing.assert_allclose(np.asarray(apply(TINY, tiny_params, toks)), np_forward(TINY, tiny_params, toks),
                               atol=2e-5, rtol=0)
    module = gpt.make_module(TINY)
    table = np.asarray(gpt.qkv0_table(module, tiny_params))
    p = jax.tree_util.tree_map(np.asarray, tiny_params)
    pos, tok = 200, 45
    x = p["wte"]["embedding"][tok] + p["wpe"][pos]
    h = (x - x.mean()) / np.sqrt(x.var() + 1e-5) * p["h_0"]["ln_1"]["scale"]
    np.testing.assert_allclose(table[pos * TINY.vocab_size + tok], h @ p["h_0"]["attn"]["c_attn"]["kernel"], atol=1e-5)


# jax >= 0.8 moved it to jax.extend.core (the jax.core name warns); jax 0.7.1 has only jax.core's.
import jax.extend.core as _jex_core  # noqa: E402

_jaxprs_in_params = getattr(_jex_core, "jaxprs_in_params", None) or jax.core.jaxprs_in_params


def _max_intermediate(jaxpr):
    best = 0
    for eqn in jaxpr.eqns:
        for v in eqn.outvars:
            best = max(best, int(np.prod(v.aval.shape)) if hasattr(v.aval, "shape") else 0)
        for sub in _jaxprs_in_params(eqn.params):
            best = max(best, _max_intermediate(sub))
    return best


def test_large_batch_memory_is_bounded_by_chunk(tiny_params):
    from steam_jax.policies.mapf_gpt.model import _forward_chunked, MapfGPT

    b, chunk = 10_240, 16
    toks = jax.ShapeDtypeStruct((b, 256), jnp.int32)
    jaxpr = jax.make_jaxpr(lambda p, t: _forward_chunked(MapfGPT(TINY), p, t, chunk))(tiny_params, toks).jaxpr
    per_chunk_attention = chunk * TINY.n_head * 256 * 256
    assert _max_intermediate(jaxpr) <= max(per_chunk_attention, b * 256 + chunk * 256)
    # without chunking the attention tensor alone would be b * n_head * 256^2
    assert b * TINY.n_head * 256 * 256 > 100 * per_chunk_attention


def test_batched_forward_merges_vmapped_episodes(tiny_params):
    fwd = make_batched_forward(TINY, chunk_size=8)
    toks = rand_tokens(3, 3 * 4).reshape(3, 4, 256)
    got = np.asarray(jax.jit(jax.vmap(fwd, in_axes=(None, 0)))(tiny_params, toks))
    for e in range(3):
        np.testing.assert_allclose(got[e], np.asarray(apply(TINY, tiny_params, toks[e])), atol=1e-6)
    big = jax.ShapeDtypeStruct((64, 128, 256), jnp.int32)
    jaxpr = jax.make_jaxpr(jax.vmap(fwd, in_axes=(None, 0)))(tiny_params, big)
    assert _max_intermediate(jaxpr.jaxpr) <= 64 * 128 * 256  # no (E, chunk, heads, T, T) blow-up
    # vmapped params fall back to a plain vmap and still agree
    pp = jax.tree_util.tree_map(lambda x: jnp.stack([x, x * 1.01]), tiny_params)
    got2 = np.asarray(jax.jit(jax.vmap(fwd))(pp, toks[:2]))
    np.testing.assert_allclose(got2[0], np.asarray(apply(TINY, tiny_params, toks[0])), atol=1e-6)


def test_bf16_compute_close_to_float32(tiny_params):
    toks = rand_tokens(4, 4)
    f32 = np.asarray(apply(TINY, tiny_params, toks))
    bf = np.asarray(apply(TINY, tiny_params, toks, dtype="bfloat16"))
    assert bf.dtype == np.float32
    assert np.abs(bf - f32).max() < 0.05 * max(1.0, np.abs(f32).max())
    with pytest.raises(ValueError, match="compute dtype"):
        apply(TINY, tiny_params, toks, dtype="float16")


def test_bad_tokens_and_params_are_named(tiny_params):
    ok = rand_tokens(5, 2)
    with pytest.raises(ValueError, match=r"0\.\.66; found 67"):
        check_tokens(np.where(ok == 3, 67, ok))
    with pytest.raises(ValueError, match="found -1"):
        apply(TINY, tiny_params, np.where(ok == 3, -1, ok))
    with pytest.raises(ValueError, match="sequence length 256, got 255"):
        apply(TINY, tiny_params, ok[:, :255])
    with pytest.raises(ValueError, match=r"shape \(B, 256\)"):
        apply(TINY, tiny_params, ok[0])
    with pytest.raises(ValueError, match="integers"):
        apply(TINY, tiny_params, ok.astype(np.float32))
    with pytest.raises(ValueError, match="chunk_size must be a positive int"):
        apply(TINY, tiny_params, ok, chunk_size=0)
    with pytest.raises(ValueError, match="missing keys: .*h_2"):
        check_params(GPTConfig(3, 2, 16), tiny_params)
    bad = {**tiny_params, "h_0": {**tiny_params["h_0"], "attn": {
        **tiny_params["h_0"]["attn"], "c_attn": {"kernel": jnp.zeros((16, 32))}}}}
    with pytest.raises(ValueError, match=r"shape mismatches: .*c_attn/kernel: expected \(16, 48\), got \(16, 32\)"):
        check_params(TINY, bad)
    with pytest.raises(ValueError, match="unexpected keys: .*extra"):
        check_params(TINY, {**tiny_params, "extra": jnp.zeros(3)})


# ----------------------------------------------------------------------------------------------
# Policy (random weights)
# ----------------------------------------------------------------------------------------------
def _obs(obstacles, positions, goals, last_actions, fields=None, active=None):
    obstacles = jnp.asarray(obstacles)
    goals = jnp.asarray(goals, jnp.int32)
    n = goals.shape[0]
    return Observation(
        obstacles=obstacles, positions=jnp.asarray(positions, jnp.int32), goals=goals,
        fields=cost2go.distance_fields(obstacles, goals) if fields is None else fields,
        active=jnp.ones((n,), bool) if active is None else jnp.asarray(active),
        last_actions=jnp.asarray(last_actions, jnp.int32), step=jnp.int32(0))


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(9)
    obs = rng.random((8, 9)) < 0.2
    free = np.argwhere(~obs)
    sel = free[rng.choice(len(free), 12, replace=False)]
    return obs, sel[:6].astype(np.int32), sel[6:].astype(np.int32)


@pytest.fixture(scope="module")
def pol(tiny_params):
    p = make_mapf_gpt_policy(TINY, tiny_params, chunk_size=4)
    return p, jax.jit(p.apply)


def test_policy_history_tokens_and_logits(tiny_params, scene, pol):
    obs, pos, goals = scene
    pol, apply_j = pol
    o0 = _obs(obs, pos, goals, -np.ones(6))
    st = pol.init(pol.params, o0, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(st), -np.ones((6, 5)))
    logits, st = apply_j(pol.params, st, o0, jax.random.PRNGKey(1))
    assert logits.shape == (6, 5) and logits.dtype == jnp.float32 and np.isfinite(np.asarray(logits)).all()
    np.testing.assert_array_equal(np.asarray(st), -np.ones((6, 5)))  # first step pushes 'n'
    hist = -np.ones((6, 5), np.int32)
    for k, acts in enumerate([[1, 2, 3, 4, 0, 1], [0, 0, 4, 4, 2, 3]]):
        o = _obs(obs, pos, goals, acts)
        logits, st = apply_j(pol.params, st, o, jax.random.PRNGKey(2))
        hist = np.concatenate([hist[:, 1:], np.array(acts)[:, None]], axis=1)
        np.testing.assert_array_equal(np.asarray(st), hist)
        toks = tokenize(obs, pos, goals, o.fields, hist)
        np.testing.assert_allclose(np.asarray(logits), np.asarray(apply(TINY, tiny_params, toks))[:, :5], atol=1e-5)
    # the agent-slot history tokens carry the chosen actions, oldest first
    toks = np.asarray(tokenize(obs, pos, goals, o.fields, hist))
    np.testing.assert_array_equal(toks[0, 125:130], [44, 44, 44, 46, 45])


def test_policy_uses_obs_fields_and_vmaps_over_episodes(tiny_params, scene, pol):
    obs, pos, goals = scene
    pol, apply_j = pol
    o = _obs(obs, pos, goals, [1, 2, 3, 4, 0, 1])
    st = pol.init(pol.params, o, None)
    l1, _ = apply_j(pol.params, st, o, None)
    warped = o.replace(fields=o.fields * 2.0)  # e.g. STEAM-corrected fields
    l2, st2 = apply_j(pol.params, st, warped, None)
    assert np.abs(np.asarray(l1) - np.asarray(l2)).max() > 1e-5
    toks = tokenize(obs, pos, goals, warped.fields, np.asarray(st2))
    np.testing.assert_allclose(np.asarray(l2), np.asarray(apply(TINY, tiny_params, toks))[:, :5], atol=1e-5)
    # three episodes in one vmapped call
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), o, warped, o)
    sts = jnp.stack([st, st, st])
    lb, _ = jax.jit(jax.vmap(pol.apply, in_axes=(None, 0, 0, None)))(pol.params, sts, batch, None)
    np.testing.assert_allclose(np.asarray(lb[1]), np.asarray(l2), atol=1e-5)
    np.testing.assert_allclose(np.asarray(lb[0]), np.asarray(l1), atol=1e-5)


def test_action_selection_sample_and_argmax(tiny_params, scene, pol):
    obs, pos, goals = scene
    pol, apply_j = pol
    o = _obs(obs, pos, goals, -np.ones(6))
    logits, _ = apply_j(pol.params, pol.init(pol.params, o, None), o, None)
    a = select_actions(logits, jax.random.PRNGKey(0), "sample")
    b = select_actions(logits, jax.random.PRNGKey(0), "sample")
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.asarray(a).min() >= 0 and np.asarray(a).max() <= 4
    np.testing.assert_array_equal(np.asarray(select_actions(logits, None, "argmax")), np.argmax(np.asarray(logits), 1))
    # sampling follows softmax(logits / T): empirical frequencies over many keys
    keys = jax.random.split(jax.random.PRNGKey(3), 4000)
    draws = np.asarray(jax.vmap(lambda k: select_actions(logits[:1] * 20, k, "sample", 2.0))(keys))[:, 0]
    p = np.asarray(jax.nn.softmax(logits[0] * 10))
    freq = np.bincount(draws, minlength=5) / len(draws)
    np.testing.assert_allclose(freq, p, atol=0.03)


def test_policy_rejects_bad_config_and_variant(tiny_params):
    with pytest.raises(ValueError, match="params do not match"):
        make_mapf_gpt_policy("2M", tiny_params)
    with pytest.raises(ValueError, match="unknown tokenizer variant"):
        make_mapf_gpt_policy(TINY, tiny_params, variant="paper")
