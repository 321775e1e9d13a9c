"""Project checkpoint format for PRIMAL2: one msgpack file (flax.serialization), no TensorFlow needed.

File content (a msgpack map), the same layout as the MAPF-GPT format with its own tag::

    {"format": "steam_jax.primal2", "version": 1,
     "metadata": {...},            # free-form, msgpack-serialisable (str/int/float/bool/list/dict)
     "params": <the network_apply param tree, float32 numpy arrays>}

The architecture is fixed (the official ``Ray_ACNet.py`` graph), so there is no config entry: the params are checked
against ``network.param_shapes()`` on save and on load. The ``format`` tag keeps a MAPF-GPT file from
loading as PRIMAL2 and the other way round. About 14.5 MB per checkpoint (3,634,852 float32).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from flax import serialization

from steam_jax._io import atomic_write_bytes, read_tagged_msgpack
from steam_jax.policies.mapf_gpt.checkpoint import FORMAT as _MAPF_GPT_FORMAT
from steam_jax.policies.mapf_gpt.checkpoint import _check_metadata, _to_numpy
from steam_jax.policies.mapf_gpt.model import _flat
from steam_jax.policies.primal2.network import check_params

FORMAT = "steam_jax.primal2"
VERSION = 1


def save_checkpoint(path, params, metadata: dict | None = None) -> Path:
    """Write ``params`` (+ ``metadata``) to ``path`` atomically (complete or absent); returns the path.

    ValueError, before anything is written, if the params do not match the PRIMAL2 network (naming
    every bad key) or the metadata is not msgpack-serialisable.
    """
    check_params(params)
    metadata = {} if metadata is None else dict(metadata)
    _check_metadata(metadata)
    payload = {"format": FORMAT, "version": VERSION, "metadata": metadata, "params": _to_numpy(params)}
    return atomic_write_bytes(path, serialization.msgpack_serialize(payload))


def _sniff_tf(path, raw):
    if path.name.endswith((".index", ".meta")) or ".data-" in path.name or ".cptk" in path.name:
        return "; it looks like a TensorFlow checkpoint: convert it with `steam-jax convert --from primal2 PREFIX OUT`"
    return None


def read_checkpoint(path) -> dict:
    """The raw payload dict (format, version, metadata, params), with its header validated."""
    return read_tagged_msgpack(path, fmt=FORMAT, version=VERSION, kind="steam_jax PRIMAL2 checkpoint",
                               noun="PRIMAL2 checkpoint", required=("params",), sniff=_sniff_tf,
                               foreign={_MAPF_GPT_FORMAT: "is a MAPF-GPT checkpoint, not a PRIMAL2 one"})


def load_checkpoint(path) -> dict:
    """Read a project PRIMAL2 checkpoint -> params (nested dict of float32 numpy arrays), exactly what
    ``network_apply`` takes. ValueError naming every missing, unexpected or mis-shaped entry."""
    params = read_checkpoint(path)["params"]
    try:
        check_params(params)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e
    bad = sorted(k for k, v in _flat(params).items() if np.asarray(v).dtype != np.float32)
    if bad:
        raise ValueError(f"{path}: params must be float32; other dtypes in {bad}")
    return params


def load_metadata(path) -> dict:
    """The checkpoint's metadata dict (empty if none was saved)."""
    return dict(read_checkpoint(path).get("metadata", {}))
