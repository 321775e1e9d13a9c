"""Project checkpoint format for MAPF-GPT: one msgpack file (flax.serialization), no torch needed.

File content (a msgpack map)::

    {"format": "steam_jax.mapf_gpt", "version": 1,
     "config": {"n_layer", "n_head", "n_embd", "vocab_size", "block_size"},
     "metadata": {...},            # free-form, msgpack-serialisable (str/int/float/bool/list/dict)
     "params": <flax param tree, float32 numpy arrays>}

Why msgpack and not orbax: a single self-describing file that is trivially copied, hashed and
written atomically (temp name + ``os.replace``); no async/directory layout, no extra dependency
beyond flax, and loading is a plain read on any host (no device placement or sharding metadata).
Checkpoints are at most ~340 MB (85M, float32), far inside what msgpack handles well.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from flax import serialization

from steam_jax._io import atomic_write_bytes, read_tagged_msgpack
from steam_jax.policies.checkpoints import REPO_CHECKPOINTS, find_default_checkpoint
from steam_jax.policies.mapf_gpt.model import GPTConfig, check_params, get_config

FORMAT = "steam_jax.mapf_gpt"
VERSION = 1


def _to_numpy(tree):
    if isinstance(tree, dict) or hasattr(tree, "items"):
        return {str(k): _to_numpy(v) for k, v in tree.items()}
    return np.asarray(tree, dtype=np.float32)


def _check_metadata(x, path="metadata"):
    if isinstance(x, dict):
        for k, v in x.items():
            if not isinstance(k, str):
                raise ValueError(f"{path}: keys must be str, got {k!r}")
            _check_metadata(v, f"{path}.{k}")
    elif isinstance(x, (list, tuple)):
        for i, v in enumerate(x):
            _check_metadata(v, f"{path}[{i}]")
    elif not (x is None or isinstance(x, (str, int, float, bool))):
        raise ValueError(f"{path}: {type(x).__name__} is not msgpack-serialisable (use str/int/float/bool/list/dict)")


def save_checkpoint(path, config, params, metadata: dict | None = None) -> Path:
    """Write ``config`` + ``params`` (+ ``metadata``) to ``path`` atomically; returns the path.

    The params are checked against the config first (ValueError on a mismatch).
    """
    cfg = get_config(config)
    check_params(cfg, params)
    metadata = {} if metadata is None else dict(metadata)
    _check_metadata(metadata)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": cfg.to_dict(),
        "metadata": metadata,
        "params": _to_numpy(params),
    }
    data = serialization.msgpack_serialize(payload)
    path = atomic_write_bytes(path, data)
    return path


def _sniff_torch(path, raw):
    if raw[:2] == b"PK" or raw[:1] == b"\x80":  # zip (torch >= 1.6) or pickle protocol header
        raise ValueError(f"{path} looks like a PyTorch checkpoint; convert it first with "
                         "convert_torch_checkpoint (steam-jax convert IN.pt OUT)")


def read_checkpoint(path) -> dict:
    """The raw payload dict (format, version, config, metadata, params), validated."""
    return read_tagged_msgpack(path, fmt=FORMAT, version=VERSION, kind="steam_jax MAPF-GPT checkpoint",
                               noun="checkpoint", required=("config", "params"), sniff=_sniff_torch)


def load_checkpoint(path, expected_config=None) -> tuple[GPTConfig, dict]:
    """Read a project checkpoint -> ``(config, params)`` (params as numpy float32 arrays).

    ``expected_config`` (name or GPTConfig) makes loading a checkpoint of another architecture an
    error. Params are always checked against the stored config.
    """
    payload = read_checkpoint(path)
    cfg = GPTConfig.from_dict(dict(payload["config"]))
    if expected_config is not None:
        want = get_config(expected_config)
        if want != cfg:
            raise ValueError(f"{path}: checkpoint holds {cfg}, expected {want}")
    params = payload["params"]
    try:
        check_params(cfg, params)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e
    return cfg, params


def load_metadata(path) -> dict:
    return dict(read_checkpoint(path).get("metadata", {}))


#: Environment variable naming the default project checkpoint (used by the CLI / registry).
CHECKPOINT_ENV = "STEAM_JAX_MAPF_GPT_CHECKPOINT"
_REPO_CHECKPOINTS = REPO_CHECKPOINTS
# A converted official 2M checkpoint wins when a user put one there; otherwise the project's own
# CPU-trained checkpoint (checkpoints/mapf-gpt-2l64-cpu.md).
DEFAULT_NAMES = ("mapf-gpt-2M.msgpack", "MAPF-GPT-2M.msgpack", "mapf-gpt-2l64-cpu.msgpack")


def default_checkpoint() -> str:
    """Path of the default MAPF-GPT checkpoint: ``$STEAM_JAX_MAPF_GPT_CHECKPOINT`` if set, else
    the first of ``DEFAULT_NAMES`` found in the repository's ``checkpoints/``: a converted official
    ``mapf-gpt-2M.msgpack`` if present, else the shipped ``mapf-gpt-2l64-cpu.msgpack``.

    Raises ``MissingCheckpointError`` (a FileNotFoundError and a ValueError) with instructions when
    there is none (e.g. a non-editable install, which does not carry ``checkpoints/``).
    """
    return find_default_checkpoint(
        "MAPF-GPT", CHECKPOINT_ENV, DEFAULT_NAMES, repo_dir=_REPO_CHECKPOINTS,
        how="download MAPF-GPT-2M.pt from huggingface.co/aandreychuk/MAPF-GPT and run "
            "`steam-jax convert MAPF-GPT-2M.pt checkpoints/mapf-gpt-2M.msgpack`")
