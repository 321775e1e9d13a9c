"""Export to the official MAPF-GPT PyTorch format (the inverse of the converter).

The torch side is tests/torch_reference.py (our own module written from the official model, with the official
state_dict key names and the tied head): the export must load into it with ``strict=True`` (the
official loader uses ``strict=False``, which would hide a misnamed key) and give the same logits.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from steam_jax.policies.mapf_gpt import (
    GPTConfig,
    apply,
    convert_torch_checkpoint,
    init_params,
    load_checkpoint,
    load_metadata,
    save_checkpoint,
)

torch = pytest.importorskip("torch")
import torch_reference  # noqa: E402  (needs torch)

from steam_jax.policies.mapf_gpt.export import HUB_NAMES, export_torch_checkpoint  # noqa: E402

TINY = GPTConfig(n_layer=2, n_head=2, n_embd=16)
pytestmark = pytest.mark.torch


def _noisy_params(cfg, seed):
    """Random params with every LayerNorm scale perturbed (a swapped or dropped LN would show)."""
    params = jax.tree_util.tree_map(np.asarray, init_params(cfg, jax.random.PRNGKey(seed)))
    rng = np.random.default_rng(seed)

    def perturb(tree):
        out = {}
        for k, v in tree.items():
            if isinstance(v, dict):
                out[k] = perturb(v)
            elif k == "scale":
                out[k] = (v + 0.3 * rng.standard_normal(v.shape)).astype(np.float32)
            else:
                out[k] = v
        return out

    return perturb(params)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    params = _noisy_params(TINY, 3)
    src = save_checkpoint(d / "tiny.msgpack", TINY, params, metadata={"step": 42, "val_loss": 0.5, "samples": 7})
    cfg, out = export_torch_checkpoint(src, d / "tiny.pt")
    assert cfg == TINY
    return params, src, out


def test_export_then_convert_is_bit_exact(exported, tmp_path):
    params, _, out = exported
    cfg, back = convert_torch_checkpoint(out, tmp_path / "back.msgpack")
    assert cfg == TINY
    _, got = load_checkpoint(back)
    flat_a = jax.tree_util.tree_flatten_with_path(params)[0]
    flat_b = dict(jax.tree_util.tree_flatten_with_path(got)[0])
    assert len(flat_a) == len(flat_b)
    for path, a in flat_a:
        b = np.asarray(flat_b[path])
        assert b.dtype == np.float32 and a.dtype == np.float32
        np.testing.assert_array_equal(b, a)  # bit for bit, every leaf
    meta = load_metadata(back)
    assert meta["iter_num"] == 42 and meta["best_val_loss"] == 0.5


def test_official_layout_and_strict_load_into_an_independent_module(exported):
    params, _, out = exported
    ckpt = torch.load(out, map_location="cpu", weights_only=True)  # torch >= 2.6 default: plain data only
    assert set(ckpt) == {"model", "model_args", "iter_num", "best_val_loss", "steam_jax_metadata"}
    assert ckpt["model_args"] == {"n_layer": 2, "n_head": 2, "n_embd": 16, "block_size": 256, "bias": False,
                                  "vocab_size": 67, "dropout": 0.0}
    sd = ckpt["model"]
    # the tied head: same values, and one shared storage as torch saves a tied module
    assert torch.equal(sd["lm_head.weight"], sd["transformer.wte.weight"])
    assert sd["lm_head.weight"].data_ptr() == sd["transformer.wte.weight"].data_ptr()
    assert all(v.dtype == torch.float32 for v in sd.values())
    args = ckpt["model_args"]
    model = torch_reference.TorchMapfGPT(args["n_layer"], args["n_head"], args["n_embd"],
                                         args["vocab_size"], args["block_size"]).eval()
    model.load_state_dict(sd, strict=True)  # raises on any missing / unexpected key or shape
    assert model.lm_head.weight is model.transformer.wte.weight  # still tied after loading
    rng = np.random.default_rng(5)
    toks = rng.integers(0, 67, (8, 256)).astype(np.int32)
    toks[:4, 251:] = 66
    with torch.no_grad():
        want = model(torch.from_numpy(toks).long()).numpy()
    got = np.asarray(apply(TINY, params, toks, chunk_size=4))
    assert np.abs(got - want).max() <= 1e-5, np.abs(got - want).max()
    np.testing.assert_array_equal(got[:, :5].argmax(1), want[:, :5].argmax(1))


def test_export_of_a_converted_official_layout_round_trips(tmp_path):
    """official-layout .pt (prefixed keys) -> convert -> export -> the same tensors, unprefixed."""
    model = torch_reference.make_model(2, 2, 16, seed=4, ln_noise=0.2)
    pt = tmp_path / "official.pt"
    torch.save(torch_reference.official_checkpoint(model, compiled_prefix=True), pt)
    convert_torch_checkpoint(pt, tmp_path / "c.msgpack")
    export_torch_checkpoint(tmp_path / "c.msgpack", tmp_path / "again.pt")
    sd = torch.load(tmp_path / "again.pt", weights_only=True)["model"]
    ref = model.state_dict()
    assert set(sd) == set(ref)
    for k in ref:
        assert torch.equal(sd[k], ref[k]), k


@pytest.mark.parametrize("name", [*HUB_NAMES, "mapf-gpt-2m.pt", "MAPF-GPT-ddg-2M.PT", "Mapf-Gpt-85M.pt"])
def test_hub_names_are_refused(exported, tmp_path, name):
    _, src, _ = exported
    with pytest.raises(ValueError, match="Hugging Face download"):
        export_torch_checkpoint(src, tmp_path / name)
    assert not (tmp_path / name).exists()


def test_bad_input_is_refused_before_writing(exported, tmp_path):
    _, src, out = exported
    with pytest.raises(ValueError, match="should end in .pt"):
        export_torch_checkpoint(src, tmp_path / "x.msgpack")
    with pytest.raises(ValueError, match="does not exist"):
        export_torch_checkpoint(tmp_path / "missing.msgpack", tmp_path / "x.pt")
    with pytest.raises(ValueError, match="looks like a PyTorch checkpoint"):
        export_torch_checkpoint(out, tmp_path / "x.pt")  # a .pt given as input
    with pytest.raises(ValueError, match="unknown export format"):
        export_torch_checkpoint(src, tmp_path / "x.pt", to="onnx")
    assert not (tmp_path / "x.pt").exists()


def test_cli_export(exported, tmp_path, capsys):
    from steam_jax.cli import main

    params, src, _ = exported
    out = tmp_path / "cli.pt"
    assert main(["export", "--to", "mapf-gpt-torch", str(src), str(out)]) == 0
    assert "mapf-gpt-torch" in capsys.readouterr().out
    sd = torch.load(out, weights_only=True)["model"]
    np.testing.assert_array_equal(sd["transformer.h.1.mlp.c_fc.weight"].numpy(),
                                  params["h_1"]["mlp"]["c_fc"]["kernel"].T)
    assert main(["export", "--to", "mapf-gpt-torch", str(src), str(tmp_path / "MAPF-GPT-2M.pt")]) == 2
    assert "Hugging Face" in capsys.readouterr().err
