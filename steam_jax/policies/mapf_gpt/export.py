"""Project checkpoint (msgpack) -> official MAPF-GPT PyTorch checkpoint (.pt): the inverse of ``convert``.

The file is what the official ``MAPFGPTInference`` (CognitiveAISystems/MAPF-GPT, ``mapf_gpt/inference.py``)
loads unchanged: ``torch.load(path)`` -> a dict with

* ``model``: the state_dict of the official ``GPT`` module, keys without the ``_orig_mod.`` prefix
  (the loader strips it when present; plain keys also load into an uncompiled module with
  ``strict=True``), float32 tensors, **both** ``transformer.wte.weight`` and ``lm_head.weight`` (one
  shared tensor, as torch saves a tied module), no bias keys and no ``attn.bias`` mask buffer;
* ``model_args``: exactly the keys of the official ``train.py`` (``n_layer, n_head, n_embd, block_size,
  bias, vocab_size, dropout``), which ``GPTConfig(**model_args)`` accepts;
* ``iter_num`` (the checkpoint's ``step`` or ``iter_num`` metadata, else 0), ``best_val_loss`` (its
  ``val_loss`` or ``best_val_loss`` metadata, when present) and ``steam_jax_metadata`` (the project metadata, plain values only), which
  the official inference ignores.

There is no ``optimizer`` entry: the file is for inference (the official ``train.py --init_from=resume``
also wants an optimizer state). Only tensors, dicts and plain values are pickled, so
``torch.load(weights_only=True)`` (torch >= 2.6's default) reads it.

The official loader calls ``load_state_dict(strict=False)``: a misnamed key would silently leave random
weights there, so the tests load the export with ``strict=True`` into an independent torch module.
It also treats the file *names* ``MAPF-GPT-2M.pt``, ``-6M``, ``-85M`` and ``MAPF-GPT-DDG-2M.pt`` as
Hugging Face downloads (``hf_hub_download`` overwrites the file before loading it), so those names are
refused here, in any letter case (case-insensitive file systems map them onto each other).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from steam_jax._io import atomic_write_bytes
from steam_jax.policies.mapf_gpt.checkpoint import load_checkpoint, load_metadata
from steam_jax.policies.mapf_gpt.model import GPTConfig, check_params

#: file names the official inference replaces by a Hugging Face download (mapf_gpt/inference.py)
HUB_NAMES = ("MAPF-GPT-2M.pt", "MAPF-GPT-6M.pt", "MAPF-GPT-85M.pt", "MAPF-GPT-DDG-2M.pt")
SUFFIXES = (".pt", ".pth")
FORMATS = ("mapf-gpt-torch",)


def model_args(cfg: GPTConfig) -> dict:
    """The official ``model_args`` dict (train.py's keys, in its order) for ``cfg``."""
    return {"n_layer": cfg.n_layer, "n_head": cfg.n_head, "n_embd": cfg.n_embd, "block_size": cfg.block_size,
            "bias": False, "vocab_size": cfg.vocab_size, "dropout": 0.0}


def params_to_state_dict(cfg: GPTConfig, params) -> dict[str, np.ndarray]:
    """Flax param tree -> official state_dict as float32 numpy arrays (torch Linear weight = kernel.T).

    ``lm_head.weight`` is the *same* array object as ``transformer.wte.weight`` (the tied head).
    Exactly inverts ``convert.state_dict_to_params``.
    """
    check_params(cfg, params)
    f32 = lambda x: np.ascontiguousarray(np.asarray(x, dtype=np.float32))
    wte = f32(params["wte"]["embedding"])
    sd = {"transformer.wte.weight": wte, "transformer.wpe.weight": f32(params["wpe"])}
    for i in range(cfg.n_layer):
        b, p = params[f"h_{i}"], f"transformer.h.{i}."
        sd[p + "ln_1.weight"] = f32(b["ln_1"]["scale"])
        sd[p + "attn.c_attn.weight"] = f32(np.asarray(b["attn"]["c_attn"]["kernel"]).T)
        sd[p + "attn.c_proj.weight"] = f32(np.asarray(b["attn"]["c_proj"]["kernel"]).T)
        sd[p + "ln_2.weight"] = f32(b["ln_2"]["scale"])
        sd[p + "mlp.c_fc.weight"] = f32(np.asarray(b["mlp"]["c_fc"]["kernel"]).T)
        sd[p + "mlp.c_proj.weight"] = f32(np.asarray(b["mlp"]["c_proj"]["kernel"]).T)
    sd["transformer.ln_f.weight"] = f32(params["ln_f"]["scale"])
    sd["lm_head.weight"] = wte  # tied
    return sd


def check_output_path(out_path) -> Path:
    """ValueError for an output name the official loader would replace by a hub download, or without
    a ``.pt``/``.pth`` suffix. Called before anything is read or computed."""
    out_path = Path(out_path)
    hub = {n.lower(): n for n in HUB_NAMES}
    if out_path.name.lower() in hub:
        raise ValueError(
            f"refusing to write {out_path}: the official MAPF-GPT inference treats the file name "
            f"{hub[out_path.name.lower()]!r} as a Hugging Face download and would overwrite it with the "
            f"official weights before loading (names refused in any case: {', '.join(HUB_NAMES)}); "
            "choose another name, e.g. mapf-gpt-mine-2M.pt")
    if out_path.suffix.lower() not in SUFFIXES:
        raise ValueError(f"output {out_path} should end in .pt (a PyTorch checkpoint), got suffix "
                         f"{out_path.suffix!r}")
    if out_path.is_dir():
        raise ValueError(f"output {out_path} is a directory; give a file path")
    return out_path


def _plain(x):
    """Metadata restricted to what ``torch.load(weights_only=True)`` accepts (str/int/float/bool/None,
    lists and dicts of them)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if x is None or isinstance(x, (str, int, float, bool)):
        return x
    return str(x)


def export_payload(cfg: GPTConfig, params, metadata: dict | None = None) -> dict:
    """The checkpoint dict (torch tensors) that :func:`export_torch_checkpoint` saves. Needs torch."""
    torch = _torch()
    sd_np = params_to_state_dict(cfg, params)
    shared = {}  # one tensor per numpy array object: keeps lm_head and wte the same tensor
    sd = {k: shared.setdefault(id(v), torch.from_numpy(v.copy())) for k, v in sd_np.items()}
    metadata = dict(metadata or {})
    # trainer checkpoints carry step/val_loss; converted official ones iter_num/best_val_loss
    step = metadata.get("step", metadata.get("iter_num", 0))
    payload = {"model": sd, "model_args": model_args(cfg), "iter_num": int(step or 0)}
    val = metadata.get("val_loss", metadata.get("best_val_loss"))
    if isinstance(val, (int, float)) and not isinstance(val, bool):
        payload["best_val_loss"] = float(val)
    payload["steam_jax_metadata"] = _plain(metadata)
    return payload


def _torch():
    try:
        import torch
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("exporting to PyTorch needs torch: pip install 'steam_jax[convert]'") from e
    return torch


def export_torch_checkpoint(in_path, out_path, *, to: str = "mapf-gpt-torch") -> tuple[GPTConfig, Path]:
    """Write the project checkpoint ``in_path`` as an official MAPF-GPT ``.pt`` at ``out_path`` (atomic).

    Returns ``(config, out_path)``. Raises ValueError for an unknown format, a refused output name
    (hub names, non-.pt suffix) or an unreadable / invalid input, before writing anything.
    """
    if to not in FORMATS:
        raise ValueError(f"unknown export format {to!r}; expected one of {FORMATS}")
    out_path = check_output_path(out_path)
    in_path = Path(in_path)
    if in_path.resolve() == out_path.resolve():
        raise ValueError(f"input and output are the same file ({in_path})")
    cfg, params = load_checkpoint(in_path)
    payload = export_payload(cfg, params, load_metadata(in_path))
    buf = io.BytesIO()
    _torch().save(payload, buf)
    return cfg, atomic_write_bytes(out_path, buf.getvalue())
