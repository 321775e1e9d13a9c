"""Project checkpoints (msgpack, no torch) and the PyTorch converter + logit parity.

Weights are RANDOM: the PyTorch side is tests/torch_reference.py (our own module written from the
official model's code), saved in the official checkpoint layout, converted, and compared with the Flax port.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import serialization

from steam_jax.policies.mapf_gpt import (
    GPTConfig,
    apply,
    convert_torch_checkpoint,
    init_params,
    load_checkpoint,
    load_metadata,
    save_checkpoint,
)

TINY = GPTConfig(n_layer=2, n_head=2, n_embd=16)


@pytest.fixture(scope="module")
def tiny_params():
    return init_params(TINY, jax.random.PRNGKey(0))


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_save_load_roundtrip_with_metadata(tmp_path, tiny_params):
    path = tmp_path / "sub" / "tiny.msgpack"
    meta = {"source": "unit-test", "step": 3, "notes": ["random weights", 1.5], "nested": {"a": True}}
    save_checkpoint(path, TINY, tiny_params, metadata=meta)
    cfg, params = load_checkpoint(path)
    assert cfg == TINY
    _leaves_equal(params, tiny_params)
    assert load_metadata(path) == meta
    toks = np.random.default_rng(0).integers(0, 67, (2, 256)).astype(np.int32)
    np.testing.assert_array_equal(np.asarray(apply(cfg, params, toks)), np.asarray(apply(TINY, tiny_params, toks)))
    assert sorted(os.listdir(path.parent)) == ["tiny.msgpack"]  # no temp file left behind


def test_atomic_overwrite_and_failed_save_keeps_old_file(tmp_path, tiny_params):
    path = tmp_path / "ck.msgpack"
    save_checkpoint(path, TINY, tiny_params, metadata={"v": 1})
    save_checkpoint(path, TINY, tiny_params, metadata={"v": 2})
    assert load_metadata(path) == {"v": 2}
    with pytest.raises(ValueError, match="not msgpack-serialisable"):
        save_checkpoint(path, TINY, tiny_params, metadata={"v": object()})
    with pytest.raises(ValueError, match="params do not match"):
        save_checkpoint(path, GPTConfig(3, 2, 16), tiny_params)
    assert load_metadata(path) == {"v": 2}
    assert sorted(os.listdir(tmp_path)) == ["ck.msgpack"]


def test_load_errors_are_clear(tmp_path, tiny_params):
    with pytest.raises(ValueError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.msgpack")
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x01\x02not a checkpoint")
    with pytest.raises(ValueError, match="not a steam_jax MAPF-GPT checkpoint"):
        load_checkpoint(junk)
    torchish = tmp_path / "model.pt"
    torchish.write_bytes(b"PK\x03\x04....")
    with pytest.raises(ValueError, match="looks like a PyTorch checkpoint"):
        load_checkpoint(torchish)
    good = tmp_path / "good.msgpack"
    save_checkpoint(good, TINY, tiny_params)
    with pytest.raises(ValueError, match="expected GPTConfig\\(n_layer=5"):
        load_checkpoint(good, expected_config="2M")
    # a file whose params do not fit its config (e.g. edited by hand)
    payload = serialization.msgpack_restore(good.read_bytes())
    payload["config"]["n_layer"] = 3
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(serialization.msgpack_serialize(payload))
    with pytest.raises(ValueError, match="missing keys: .*h_2"):
        load_checkpoint(bad)
    payload["config"]["n_layer"] = 2
    payload["version"] = 99
    bad.write_bytes(serialization.msgpack_serialize(payload))
    with pytest.raises(ValueError, match="unsupported checkpoint version 99"):
        load_checkpoint(bad)


# ----------------------------------------------------------------------------------------------
# PyTorch converter (skipped without torch)
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tr():
    pytest.importorskip("torch")
    import torch_reference

    return torch_reference


@pytest.mark.torch
@pytest.mark.parametrize("name,dims,batch", [("2M", (5, 5, 160), 16), ("6M", (8, 8, 256), 8)])
def test_torch_parity_after_conversion(tmp_path, tr, name, dims, batch):
    import torch

    model = tr.make_model(*dims, seed=1, ln_noise=0.2)
    pt = tmp_path / f"{name}.pt"
    torch.save(tr.official_checkpoint(model, compiled_prefix=True), pt)
    cfg, out = convert_torch_checkpoint(pt, tmp_path / f"{name}.msgpack")
    assert (cfg.n_layer, cfg.n_head, cfg.n_embd) == dims
    cfg2, params = load_checkpoint(out, expected_config=name)
    rng = np.random.default_rng(2)
    toks = rng.integers(0, 67, (batch, 256)).astype(np.int32)
    toks[: batch // 2, 251:] = 66  # realistic tail of pad tokens on half the rows
    with torch.no_grad():
        want = model(torch.from_numpy(toks).long()).numpy()
    with jax.default_matmul_precision("highest"):
        got = np.asarray(apply(cfg2, params, toks, chunk_size=batch // 2))
    assert np.abs(got - want).max() <= 1e-5, np.abs(got - want).max()
    np.testing.assert_array_equal(got[:, :5].argmax(1), want[:, :5].argmax(1))
    meta = load_metadata(out)
    assert meta["iter_num"] == 123 and meta["model_args"]["n_layer"] == dims[0]


@pytest.mark.torch
def test_converter_rejects_bad_checkpoints(tmp_path, tr):
    import torch

    model = tr.make_model(2, 2, 16, seed=0)
    base = tr.official_checkpoint(model, compiled_prefix=False)  # unprefixed keys are fine too
    ok = tmp_path / "ok.pt"
    torch.save(base, ok)
    cfg, _ = convert_torch_checkpoint(ok, tmp_path / "ok.msgpack")
    assert cfg == TINY

    def conv(ckpt, match):
        p = tmp_path / "x.pt"
        torch.save(ckpt, p)
        with pytest.raises(ValueError, match=match):
            convert_torch_checkpoint(p, tmp_path / "x.msgpack")
        assert not (tmp_path / "x.msgpack").exists()

    sd = dict(base["model"])
    missing = {k: v for k, v in sd.items() if k != "transformer.h.1.mlp.c_fc.weight"}
    conv({**base, "model": missing}, r"missing keys: \['transformer.h.1.mlp.c_fc.weight'\]")
    conv({**base, "model": {**sd, "transformer.h.0.attn.c_attn.bias": torch.zeros(48)}},
         r"unexpected keys: \['transformer.h.0.attn.c_attn.bias'\]")
    conv({**base, "model_args": {**base["model_args"], "n_embd": 32}},
         r"shape mismatches: .*expected \(96, 32\), got \(48, 16\)")
    conv({**base, "model_args": {**base["model_args"], "n_layer": 3}}, r"missing keys: .*transformer.h.2")
    conv({**base, "model_args": {**base["model_args"], "bias": True}}, "bias=True")
    conv({**base, "model_args": {**base["model_args"], "vocab_size": 50304}}, "vocab_size=50304")
    untied = {**sd, "lm_head.weight": sd["lm_head.weight"] + 1.0}
    conv({**base, "model": untied}, "lm_head.weight differs")
    conv({"state_dict": sd}, "expected the official MAPF-GPT layout")
    garbage = tmp_path / "g.pt"
    garbage.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="could not read"):
        convert_torch_checkpoint(garbage, tmp_path / "g.msgpack")


def test_default_checkpoint_env_var(tmp_path, tiny_params, monkeypatch):
    from steam_jax.policies.mapf_gpt import default_checkpoint
    from steam_jax.policies.mapf_gpt.checkpoint import CHECKPOINT_ENV

    path = save_checkpoint(tmp_path / "c.msgpack", TINY, tiny_params)
    monkeypatch.setenv(CHECKPOINT_ENV, str(path))
    assert default_checkpoint() == str(path)
    monkeypatch.setenv(CHECKPOINT_ENV, str(tmp_path / "missing.msgpack"))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        default_checkpoint()


def test_shipped_default_is_2l64_and_an_official_2m_wins(tmp_path, monkeypatch):
    """In a checkout the default is the shipped 2l64; a converted official 2M placed in checkpoints/
    wins over it; a file of another name (a retired checkpoint) is never picked."""
    from steam_jax.policies.mapf_gpt import checkpoint as ck

    monkeypatch.delenv(ck.CHECKPOINT_ENV, raising=False)
    assert Path(ck.default_checkpoint()).name == "mapf-gpt-2l64-cpu.msgpack"
    assert ck.load_checkpoint(ck.default_checkpoint())[0].n_layer == 2  # the file is the 2l64 shape
    monkeypatch.setattr(ck, "_REPO_CHECKPOINTS", tmp_path)
    (tmp_path / "mapf-gpt-3l128-cpu-v2.msgpack").write_bytes(b"")
    with pytest.raises(FileNotFoundError):
        ck.default_checkpoint()
    (tmp_path / "mapf-gpt-2l64-cpu.msgpack").write_bytes(b"")
    assert Path(ck.default_checkpoint()).name == "mapf-gpt-2l64-cpu.msgpack"
    (tmp_path / "mapf-gpt-2M.msgpack").write_bytes(b"")
    assert Path(ck.default_checkpoint()).name == "mapf-gpt-2M.msgpack"
