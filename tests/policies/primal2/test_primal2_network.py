"""PRIMAL2 network, project checkpoint format and the official-TF1-checkpoint converter.

* parity with the OFFICIAL graph: primal2-reference/network in the shared test data holds an
  official-layout TF1 checkpoint (random weights, noisy Adam slots / beta powers) and the official
  graph's outputs for 16 agents x 3 steps with carried LSTM state (needs the [tf] extra; skipped
  cleanly without it);
* parity with an independent float64 numpy forward pass written here from the raw arrays (no TF);
* a checkpoint written by TensorFlow itself (tf.compat.v1 variables + Adam slots, Saver) round trip;
* bad checkpoints (missing / extra / mis-shaped variables) are refused naming each offender.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from steam_jax.policies.primal2 import checkpoint as ckpt
from steam_jax.policies.primal2 import convert
from steam_jax.policies.primal2.network import (
    NUM_PARAMS,
    init_params,
    network_apply,
    network_apply_sequence,
    network_trunk,
    num_params,
    param_shapes,
    zero_carry,
)
from conftest import SHARED  # the one place ../shared is resolved

REF_DIR = SHARED / "primal2-reference" / "network"
B = 4


def _rand_inputs(rng, lead):
    """Inputs in each channel's value range (as in the reference fixture)."""
    maps = np.zeros((*lead, 11, 11, 11), np.float32)
    maps[..., 0:4, :, :] = rng.integers(0, 2, (*lead, 4, 11, 11))
    maps[..., 4, :, :] = rng.choice([-1.0, 0.0, 0.25, 0.5, 1.0], (*lead, 11, 11))
    maps[..., 5, :, :] = rng.integers(-1, 2, (*lead, 11, 11))
    maps[..., 6:8, :, :] = rng.integers(-6, 7, (*lead, 2, 11, 11))
    maps[..., 8:11, :, :] = rng.integers(0, 4, (*lead, 3, 11, 11))
    d = rng.normal(size=(*lead, 2))
    mag = np.linalg.norm(d, axis=-1, keepdims=True)
    vectors = np.concatenate([d / mag, np.minimum(mag * 20, 60)], axis=-1).astype(np.float32)
    return maps, vectors


@pytest.fixture(scope="module")
def params(primal2_noisy_params):
    return primal2_noisy_params()


# ---------------------------------------------------------------- shapes, init

def test_parameter_count_and_layout():
    p = init_params(jax.random.PRNGKey(0))
    assert num_params(p) == NUM_PARAMS == 3_634_852
    per_layer = {k: num_params(v) for k, v in p.items()}
    assert per_layer["conv1a"] == 12_800 and per_layer["conv3"] == 256_500 and per_layer["goal_fc"] == 48
    assert all(per_layer[k] == 147_584 for k in ("conv1b", "conv1c", "conv2a", "conv2b", "conv2c"))
    assert per_layer["h1"] == per_layer["h2"] == 262_656 and per_layer["lstm"] == 2_099_200
    assert per_layer["policy"] == 2_560 and per_layer["value"] == 512
    # the converter's table and the network agree on every name and shape
    want = {f"{layer}/{leaf}": shape for (layer, leaf), shape in convert.VARIABLES.values()}
    got = {f"{layer}/{leaf}": shape for layer, d in param_shapes().items() for leaf, shape in d.items()}
    assert want == got and len(convert.VARIABLES) == 24


def test_initialisers_follow_the_official_network():
    p = jax.tree_util.tree_map(np.asarray, init_params(jax.random.PRNGKey(3)))
    np.testing.assert_allclose(np.linalg.norm(p["policy"]["kernel"], axis=0), 0.2, rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(p["value"]["kernel"], axis=0), 1.0, rtol=1e-5)
    assert all(not v["bias"].any() for v in p.values() if "bias" in v)
    assert np.abs(p["lstm"]["kernel"]).max() <= np.sqrt(6 / 3072) + 1e-7  # Glorot uniform, +-0.0442
    for name, fan_in in (("conv1a", 99), ("conv1b", 1152), ("conv3", 512)):
        sigma = np.sqrt(1.3 * 2 / fan_in)  # contrib variance_scaling: truncated normal at 2 sigma
        k = p[name]["kernel"]
        assert np.abs(k).max() <= 2 * sigma + 1e-6 and 0.8 * sigma < k.std() < 0.95 * sigma


def test_bad_inputs_raise_before_compute(params):
    maps, vec = _rand_inputs(np.random.default_rng(0), (B,))
    with pytest.raises(ValueError, match="maps must have shape"):
        network_apply(params, maps.transpose(0, 2, 3, 1)[..., :10], vec, zero_carry(B))
    with pytest.raises(ValueError, match="carry c must have shape"):
        network_apply(params, maps, vec, zero_carry(B + 1))
    with pytest.raises(ValueError, match="vectors must have shape"):
        network_apply(params, maps, vec[:, :2], zero_carry(B))
    with pytest.raises(ValueError, match="reset must have shape"):
        network_apply_sequence(params, maps[:, None], vec[:, None], zero_carry(B), reset=np.zeros((B, 2), bool))
    bad = {k: v for k, v in params.items() if k != "h2"}
    with pytest.raises(ValueError, match="h2/kernel"):
        network_apply(bad, maps, vec, zero_carry(B))


# ---------------------------------------------------------------- numpy float64 reference

def _np_forward(p, maps, vectors, carry):
    """Independent float64 forward pass of PRIMAL2's Ray_ACNet.py (github.com/marmotlab/PRIMAL2) from the raw arrays."""
    p = {k: {kk: np.asarray(vv, np.float64) for kk, vv in v.items()} for k, v in p.items()}
    relu = lambda x: np.maximum(x, 0)  # noqa: E731
    sig = lambda x: 1 / (1 + np.exp(-x))  # noqa: E731

    def conv(x, layer, same):
        k = p[layer]["kernel"]
        if same:
            x = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
        win = np.lib.stride_tricks.sliding_window_view(x, k.shape[:2], axis=(1, 2))  # b h w c i j
        return np.einsum("bhwcij,ijco->bhwo", win, k) + p[layer]["bias"]

    def pool(x):
        n = x.shape[1] // 2
        return x[:, : 2 * n, : 2 * n].reshape(x.shape[0], n, 2, n, 2, -1).max(axis=(2, 4))

    x = np.asarray(maps, np.float64).transpose(0, 2, 3, 1)
    for layer in ("conv1a", "conv1b", "conv1c"):
        x = relu(conv(x, layer, True))
    x = pool(x)
    for layer in ("conv2a", "conv2b", "conv2c"):
        x = relu(conv(x, layer, True))
    x = pool(x)
    feat = relu(conv(x, "conv3", False).reshape(len(x), -1))
    goal = relu(np.asarray(vectors, np.float64) @ p["goal_fc"]["kernel"] + p["goal_fc"]["bias"])
    hid = np.concatenate([feat, goal], axis=1)
    h1 = relu(hid @ p["h1"]["kernel"] + p["h1"]["bias"])
    h3 = relu(h1 @ p["h2"]["kernel"] + p["h2"]["bias"] + hid)
    c, h = (np.asarray(a, np.float64) for a in carry)
    z = np.concatenate([h3, h], axis=1) @ p["lstm"]["kernel"] + p["lstm"]["bias"]
    i, j, f, o = np.split(z, 4, axis=1)
    c = c * sig(f + 1.0) + sig(i) * np.tanh(j)
    h = np.tanh(c) * sig(o)
    return h @ p["policy"]["kernel"], (h @ p["value"]["kernel"])[:, 0], (c, h), h3


def test_matches_float64_numpy_reference_over_steps(params):
    rng = np.random.default_rng(2)
    carry, ref_carry = zero_carry(B), (np.zeros((B, 512)),) * 2
    for _ in range(3):
        maps, vec = _rand_inputs(rng, (B,))
        vec[0] = 0.0  # on its goal
        logits, value, carry = network_apply(params, maps, vec, carry)
        rl, rv, ref_carry, rh3 = _np_forward(params, maps, vec, ref_carry)
        assert np.ptp(rl, axis=1).mean() > 1.0  # outputs are O(1..10), so the tolerance tests something
        np.testing.assert_allclose(np.asarray(logits), rl, atol=1e-5, rtol=0)
        np.testing.assert_allclose(np.asarray(value), rv, atol=1e-5, rtol=0)
        np.testing.assert_allclose(np.asarray(carry[0]), ref_carry[0], atol=1e-5, rtol=0)
        np.testing.assert_allclose(np.asarray(carry[1]), ref_carry[1], atol=1e-5, rtol=0)
        # The trunk's 512-wide hidden layer sums ~1e3 float32 terms of O(10) before the ReLU: elements
        # that cancel to O(1) keep that absolute error (1.4e-5 seen once, 2026-12-17, jaxlib 0.10.2),
        # so 5e-5 here (the logits, value and carry above stay at 1e-5).
        np.testing.assert_allclose(np.asarray(network_trunk(params, maps, vec)), rh3, atol=5e-5, rtol=1e-6)
        assert logits.dtype == value.dtype == carry[0].dtype == jnp.float32


def test_sequence_equals_successive_steps_with_reset(params):
    t = 4
    maps, vec = _rand_inputs(np.random.default_rng(4), (B, t))
    c0 = tuple(jnp.asarray(np.random.default_rng(5).normal(0, 0.5, (B, 512)), jnp.float32) for _ in range(2))
    reset = np.zeros((B, t), bool)
    reset[1, 2] = reset[2, 0] = True  # a new episode starts mid-chunk / at the chunk start
    logits, value, carry = network_apply_sequence(params, maps, vec, c0, reset=reset)
    assert logits.shape == (B, t, 5) and value.shape == (B, t)
    step_carry = c0
    # The scan body and the single step are compiled separately, so XLA may sum in another order:
    # jaxlib 0.10.2 differs by up to 5e-6 on logits of magnitude 8 (~10 ulp; 0.7.1: <= 1.1e-6). A
    # mishandled reset moves later logits by > 1e-3 (asserted below), far outside this tolerance.
    tol = 1e-5
    for s in range(t):
        keep = ~reset[:, s, None]
        step_carry = tuple(jnp.where(keep, a, 0.0) for a in step_carry)
        lg, v, step_carry = network_apply(params, maps[:, s], vec[:, s], step_carry)
        np.testing.assert_allclose(np.asarray(logits[:, s]), np.asarray(lg), atol=tol, rtol=0)
        np.testing.assert_allclose(np.asarray(value[:, s]), np.asarray(v), atol=tol, rtol=0)
    for a, b in zip(carry, step_carry):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=tol, rtol=0)
    # reset=None is the same as all-False, and the reset really changed row 1's later steps
    l2, _, _ = network_apply_sequence(params, maps, vec, c0)
    np.testing.assert_array_equal(np.asarray(l2[0]), np.asarray(logits[0]))
    assert np.abs(np.asarray(l2[1, 2:]) - np.asarray(logits[1, 2:])).max() > 1e-3


def test_bfloat16_compute_is_close_and_float32_out(params):
    maps, vec = _rand_inputs(np.random.default_rng(6), (B,))
    l32, v32, _ = network_apply(params, maps, vec, zero_carry(B))
    l16, v16, (c16, _) = network_apply(params, maps, vec, zero_carry(B), dtype="bfloat16")
    assert l16.dtype == v16.dtype == c16.dtype == jnp.float32
    err = np.abs(np.asarray(l16) - np.asarray(l32)).max()
    assert 0 < err < 0.05 * np.abs(np.asarray(l32)).max()  # really bf16, and still the same function
    with pytest.raises(ValueError, match="compute dtype"):
        network_apply(params, maps, vec, zero_carry(B), dtype="float16")


# ---------------------------------------------------------------- project format

def test_project_checkpoint_roundtrip_is_bit_exact(tmp_path, params):
    path = tmp_path / "sub" / "p2.msgpack"
    meta = {"source": "unit-test", "episode": 3, "nested": {"a": [1, 2.5, True]}}
    ckpt.save_checkpoint(path, params, metadata=meta)
    loaded = ckpt.load_checkpoint(path)
    assert ckpt.load_metadata(path) == meta
    assert jax.tree_util.tree_structure(loaded) == jax.tree_util.tree_structure(params)
    for a, b in zip(jax.tree_util.tree_leaves(loaded), jax.tree_util.tree_leaves(params)):
        assert a.dtype == np.float32
        np.testing.assert_array_equal(a, b)
    assert sorted(os.listdir(path.parent)) == ["p2.msgpack"]  # no temp file left behind


def test_project_checkpoint_refuses_bad_params_and_other_formats(tmp_path, params):
    bad = {k: v for k, v in params.items() if k != "value"}
    bad["h1"] = {"kernel": params["h1"]["kernel"][:, :7], "bias": params["h1"]["bias"]}
    bad["extra"] = {"kernel": np.zeros(3, np.float32)}
    with pytest.raises(ValueError) as e:
        ckpt.save_checkpoint(tmp_path / "x.msgpack", bad)
    for name in ("value/kernel", "h1/kernel", "extra/kernel"):
        assert name in str(e.value)
    assert not (tmp_path / "x.msgpack").exists()
    # a file holding a bad tree (written by hand) is refused on load, naming the keys
    raw = {"format": ckpt.FORMAT, "version": ckpt.VERSION, "metadata": {},
           "params": {k: v for k, v in params.items() if k != "lstm"}}
    (tmp_path / "y.msgpack").write_bytes(serialization.msgpack_serialize(raw))
    with pytest.raises(ValueError, match="lstm/bias.*lstm/kernel"):
        ckpt.load_checkpoint(tmp_path / "y.msgpack")
    # MAPF-GPT and PRIMAL2 files never load as each other
    from steam_jax.policies import mapf_gpt
    tiny = mapf_gpt.GPTConfig(n_layer=1, n_head=1, n_embd=8)
    mapf_gpt.save_checkpoint(tmp_path / "gpt.msgpack", tiny, mapf_gpt.init_params(tiny, jax.random.PRNGKey(0)))
    with pytest.raises(ValueError, match="MAPF-GPT checkpoint, not a PRIMAL2"):
        ckpt.load_checkpoint(tmp_path / "gpt.msgpack")
    ckpt.save_checkpoint(tmp_path / "p2.msgpack", params)
    with pytest.raises(ValueError, match="not a steam_jax MAPF-GPT checkpoint"):
        mapf_gpt.load_checkpoint(tmp_path / "p2.msgpack")
    with pytest.raises(ValueError, match="does not exist"):
        ckpt.load_checkpoint(tmp_path / "missing.msgpack")


# ---------------------------------------------------------------- converter logic (no TF)

def _official_tensors(params, adam=True):
    out = {convert.SCOPE + name: params[layer][leaf] for name, ((layer, leaf), _) in convert.VARIABLES.items()}
    if adam:
        for name in list(out):
            out[name + "/Adam"] = out[name] * 0 + 7.0
            out[name + "/Adam_1"] = out[name] * 0 - 3.0
        out["beta1_power"] = np.float32(0.9)
        out["beta2_power"] = np.float32(0.999)
    return out


def test_variable_mapping_ignores_optimizer_state(params):
    tensors = _official_tensors(params)
    assert len(tensors) == 74
    got = convert.variables_to_params(tensors)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(params)):
        np.testing.assert_array_equal(a, b)
    w, ign, unk = convert.classify_variables(tensors)
    assert (len(w), len(ign), unk) == (24, 50, [])


@pytest.mark.parametrize("defect, needle", [
    ("missing", "missing keys: ['global/qvalues/rnn/basic_lstm_cell/bias']"),
    ("extra", "unexpected keys: ['global/qvalues/fully_connected_5/weights']"),
    ("slot_of_unknown", "unexpected keys: ['global/qvalues/Conv_7/weights/Adam']"),
    ("other_scope", "unexpected keys: ['worker_0/qvalues/Conv/weights']"),
    ("misshaped", "global/qvalues/Conv_6/weights: expected (2, 2, 128, 500), got (2, 2, 128, 499)"),
    ("int", "non-float weights ['global/qvalues/fully_connected/biases: int32']"),
    ("nan", "non-finite values in ['global/qvalues/fully_connected_2/weights']"),
])
def test_bad_variables_are_named(params, defect, needle):
    t = _official_tensors(params)
    if defect == "missing":
        del t["global/qvalues/rnn/basic_lstm_cell/bias"]
    elif defect == "extra":
        t["global/qvalues/fully_connected_5/weights"] = np.zeros((512, 3), np.float32)
    elif defect == "slot_of_unknown":
        t["global/qvalues/Conv_7/weights/Adam"] = np.zeros(3, np.float32)
    elif defect == "other_scope":
        t["worker_0/qvalues/Conv/weights"] = t["global/qvalues/Conv/weights"]
    elif defect == "misshaped":
        t["global/qvalues/Conv_6/weights"] = t["global/qvalues/Conv_6/weights"][..., :499]
    elif defect == "int":
        t["global/qvalues/fully_connected/biases"] = np.zeros(12, np.int32)
    elif defect == "nan":
        t["global/qvalues/fully_connected_2/weights"] = t["global/qvalues/fully_connected_2/weights"].copy()
        t["global/qvalues/fully_connected_2/weights"][3, 4] = np.nan
    with pytest.raises(ValueError) as e:
        convert.variables_to_params(t)
    assert needle in str(e.value)


def test_prefix_resolution(tmp_path):
    with pytest.raises(ValueError, match="model-5.cptk.index does not exist"):
        convert.resolve_prefix(tmp_path / "model-5.cptk")
    (tmp_path / "model-5.cptk.index").write_bytes(b"")
    with pytest.raises(ValueError, match="no model-5.cptk.data-"):
        convert.resolve_prefix(tmp_path / "model-5.cptk")
    (tmp_path / "model-5.cptk.data-00000-of-00001").write_bytes(b"")
    (tmp_path / "checkpoint").write_text('model_checkpoint_path: "model-5.cptk"\n')
    want = tmp_path / "model-5.cptk"
    for given in ("model-5.cptk", "model-5.cptk.index", "model-5.cptk.meta", "model-5.cptk.data-00000-of-00001"):
        assert convert.resolve_prefix(tmp_path / given) == want
    assert convert.resolve_prefix(tmp_path) == want


# ---------------------------------------------------------------- with TensorFlow ([tf] extra)

@pytest.fixture(scope="module")
def tf():
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    return pytest.importorskip("tensorflow")


@pytest.fixture(scope="module")
def reference_params(tf, tmp_path_factory):
    """The shared official-layout checkpoint, converted through the CLI."""
    if not (REF_DIR / "reference.npz").is_file():
        pytest.skip(f"PRIMAL2 reference not found at {REF_DIR} (set STEAM_JAX_SHARED)")
    from steam_jax.cli import main
    out = tmp_path_factory.mktemp("p2ref") / "ref.msgpack"
    assert main(["convert", "--from", "primal2", str(REF_DIR / "model-0.cptk"), str(out)]) == 0
    meta = ckpt.load_metadata(out)
    assert meta["ignored_variables"] == 50 and meta["episode"] == 0 and meta["tensorflow_version"] == tf.__version__
    return ckpt.load_checkpoint(out)


def test_official_graph_parity_with_carried_state(reference_params):
    ref = np.load(REF_DIR / "reference.npz")
    carry = zero_carry(16)
    for t in range(3):
        logits, value, carry = network_apply(reference_params, ref["maps"][t], ref["vectors"][t], carry)
        got = {"logits": logits, "value": value, "c": carry[0], "h": carry[1],
               "h3": network_trunk(reference_params, ref["maps"][t], ref["vectors"][t]),
               "policy": jax.nn.softmax(logits), "valids": jax.nn.sigmoid(logits)}
        for k, v in got.items():
            np.testing.assert_allclose(np.asarray(v), ref[k][t], atol=2e-5, rtol=1e-6, err_msg=f"{k} step {t}")
    # the sequence form reproduces the same three steps from one call
    sl, sv, (sc, sh), sh3 = network_apply_sequence(reference_params, ref["maps"].swapaxes(0, 1),
                                                   ref["vectors"].swapaxes(0, 1), zero_carry(16), return_h3=True)
    np.testing.assert_allclose(np.asarray(sl), ref["logits"].swapaxes(0, 1), atol=2e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(sv), ref["value"].swapaxes(0, 1), atol=2e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(sh), ref["h"][2], atol=2e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(sc), ref["c"][2], atol=2e-5, rtol=0)


def _write_tf_checkpoint(tf, prefix, tensors, adam_steps=1):
    """tf.compat.v1 variables with the given full names, Adam slots via a real AdamOptimizer step,
    saved with tf.compat.v1.train.Saver (the official driver's writer). Returns the saved values."""
    v1 = tf.compat.v1
    g = tf.Graph()
    with g.as_default():
        variables = {}
        for name, value in tensors.items():
            scope, leaf = name.rsplit("/", 1)
            with v1.variable_scope(scope):
                variables[name] = v1.get_variable(leaf, initializer=tf.constant(value))
        floats = [v for v in variables.values() if v.dtype.base_dtype == tf.float32]
        loss = tf.add_n([tf.reduce_sum(tf.square(v)) for v in floats])
        train = v1.train.AdamOptimizer(1e-3).minimize(loss)
        saver = v1.train.Saver()
        with v1.Session(graph=g) as sess:
            sess.run(v1.global_variables_initializer())
            for _ in range(adam_steps):
                sess.run(train)
            values = sess.run(variables)
            saver.save(sess, str(prefix), write_meta_graph=False)
    return values


def test_tf_written_checkpoint_round_trip(tf, tmp_path, params):
    official = _official_tensors(params, adam=False)
    values = _write_tf_checkpoint(tf, tmp_path / "model-7.cptk", official)
    names = tf.train.load_checkpoint(str(tmp_path / "model-7.cptk")).get_variable_to_shape_map()
    assert len(names) == 74 and "beta1_power" in names and "global/qvalues/Conv/weights/Adam_1" in names
    out = convert.convert_tf_checkpoint(tmp_path, tmp_path / "out.msgpack", metadata={"note": "tf-written"})
    meta = ckpt.load_metadata(out)
    assert meta["episode"] == 7 and meta["ignored_variables"] == 50 and meta["note"] == "tf-written"
    got = ckpt.load_checkpoint(out)
    for name, ((layer, leaf), _) in convert.VARIABLES.items():
        np.testing.assert_array_equal(got[layer][leaf], values[convert.SCOPE + name])  # bit-exact copy
    assert not np.array_equal(got["conv1a"]["kernel"], params["conv1a"]["kernel"])  # the Adam step moved it


def test_tf_written_bad_checkpoint_names_every_offender(tf, tmp_path, params):
    t = _official_tensors(params, adam=False)
    del t["global/qvalues/fully_connected_4/weights"]
    t["global/qvalues/Conv_2/biases"] = t["global/qvalues/Conv_2/biases"][:100]
    t["global/qvalues/blocking/weights"] = np.zeros((512, 1), np.float32)
    _write_tf_checkpoint(tf, tmp_path / "model-1.cptk", t, adam_steps=0)
    with pytest.raises(ValueError) as e:
        convert.convert_tf_checkpoint(tmp_path / "model-1.cptk.index", tmp_path / "bad.msgpack")
    msg = str(e.value)
    assert "missing keys: ['global/qvalues/fully_connected_4/weights']" in msg
    # the unknown variable's Adam slots are unknown too (only the 24 weights' slots are ignored)
    assert ("unexpected keys: ['global/qvalues/blocking/weights', 'global/qvalues/blocking/weights/Adam', "
            "'global/qvalues/blocking/weights/Adam_1']") in msg
    assert "global/qvalues/Conv_2/biases: expected (128,), got (100,)" in msg
    assert not (tmp_path / "bad.msgpack").exists()


def test_cli_convert_keeps_the_mapf_gpt_form():
    from steam_jax.cli import build_parser
    args = build_parser().parse_args(["convert", "IN.pt", "OUT.msgpack"])
    assert (args.source, args.input, args.output) == ("mapf-gpt", "IN.pt", "OUT.msgpack")
    args = build_parser().parse_args(["convert", "--from", "primal2", "model-3.cptk", "OUT.msgpack"])
    assert (args.source, args.input) == ("primal2", "model-3.cptk")
