"""Official PRIMAL2 TF1 checkpoint (``model-N.cptk.index`` / ``.data-*``) -> project checkpoint (msgpack).

Reading uses TensorFlow's checkpoint reader (``tf.train.load_checkpoint``), imported only here and
only when called: ``pip install 'steam_jax[tf]'`` (tensorflow-cpu 2.19, see docs/primal2.md).

Exactly the 24 weight tensors of the official graph are kept (layouts are already Flax's: conv kernels HWIO,
dense kernels [in, out], so every tensor is copied unchanged, the LSTM bias included: the forget bias
+1 is added at run time by the network, never folded in)::

    global/qvalues/Conv{,_1,_2}/{weights,biases}          -> conv1a, conv1b, conv1c / {kernel,bias}
    global/qvalues/Conv_{3,4,5}/{weights,biases}          -> conv2a, conv2b, conv2c / {kernel,bias}
    global/qvalues/Conv_6/{weights,biases}                -> conv3 / {kernel,bias}       [2,2,128,500]
    global/qvalues/fully_connected/{weights,biases}       -> goal_fc / {kernel,bias}     [3,12]
    global/qvalues/fully_connected_1/{weights,biases}     -> h1 / {kernel,bias}          [512,512]
    global/qvalues/fully_connected_2/{weights,biases}     -> h2 / {kernel,bias}          [512,512]
    global/qvalues/fully_connected_3/weights              -> policy / kernel             [512,5]
    global/qvalues/fully_connected_4/weights              -> value / kernel              [512,1]
    global/qvalues/rnn/basic_lstm_cell/{kernel,bias}      -> lstm / {kernel,bias}        [1024,2048]

Ignored by rule (never read): the optimiser state ``global/qvalues/<weight>/Adam`` and ``/Adam_1`` of
those 24 weights, and the root-level ``beta1_power`` / ``beta2_power``. Anything else (another scope,
an Adam slot of an unknown variable, a misspelt name), a missing weight, a mis-shaped or non-float
weight, or a non-finite value stops the conversion with a ValueError naming each offender.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from steam_jax.policies.mapf_gpt.model import raise_on_shape_diff
from steam_jax.policies.primal2.checkpoint import save_checkpoint
from steam_jax.policies.primal2.network import check_params

SCOPE = "global/qvalues/"
#: official variable name (under SCOPE) -> (project param path, shape)
VARIABLES: dict[str, tuple[tuple[str, str], tuple[int, ...]]] = {}
for _i, (_tf, _ours) in enumerate([("Conv", "conv1a"), ("Conv_1", "conv1b"), ("Conv_2", "conv1c"),
                                    ("Conv_3", "conv2a"), ("Conv_4", "conv2b"), ("Conv_5", "conv2c")]):
    VARIABLES[f"{_tf}/weights"] = ((_ours, "kernel"), (3, 3, 11 if _i == 0 else 128, 128))
    VARIABLES[f"{_tf}/biases"] = ((_ours, "bias"), (128,))
VARIABLES.update({
    "Conv_6/weights": (("conv3", "kernel"), (2, 2, 128, 500)),
    "Conv_6/biases": (("conv3", "bias"), (500,)),
    "fully_connected/weights": (("goal_fc", "kernel"), (3, 12)),
    "fully_connected/biases": (("goal_fc", "bias"), (12,)),
    "fully_connected_1/weights": (("h1", "kernel"), (512, 512)),
    "fully_connected_1/biases": (("h1", "bias"), (512,)),
    "fully_connected_2/weights": (("h2", "kernel"), (512, 512)),
    "fully_connected_2/biases": (("h2", "bias"), (512,)),
    "fully_connected_3/weights": (("policy", "kernel"), (512, 5)),
    "fully_connected_4/weights": (("value", "kernel"), (512, 1)),
    "rnn/basic_lstm_cell/kernel": (("lstm", "kernel"), (1024, 2048)),
    "rnn/basic_lstm_cell/bias": (("lstm", "bias"), (2048,)),
})
#: optimiser variables outside SCOPE, ignored by rule
IGNORED_ROOT = ("beta1_power", "beta2_power")
_SLOT_SUFFIXES = ("/Adam", "/Adam_1")
_DATA_SUFFIX = re.compile(r"\.data-\d{5}-of-\d{5}$")


def classify_variables(names) -> tuple[list[str], list[str], list[str]]:
    """Split checkpoint variable names into ``(weights, ignored, unknown)`` (full names, sorted)."""
    weights, ignored, unknown = [], [], []
    for name in sorted(names):
        rest = name[len(SCOPE):] if name.startswith(SCOPE) else None
        if rest is not None and rest in VARIABLES:
            weights.append(name)
        elif name in IGNORED_ROOT or (rest is not None and any(
                rest.endswith(s) and rest[: -len(s)] in VARIABLES for s in _SLOT_SUFFIXES)):
            ignored.append(name)
        else:
            unknown.append(name)
    return weights, ignored, unknown


def check_variables(shapes: dict, dtypes: dict | None = None) -> list[str]:
    """Validate a checkpoint's ``{name: shape}`` (and ``{name: dtype name}``) map.

    Returns the ignored names; raises ValueError listing every missing, unexpected (unknown) and
    mis-shaped weight, and every weight whose dtype is not floating point.
    """
    weights, ignored, unknown = classify_variables(shapes)
    want = {SCOPE + k: shape for k, (_, shape) in VARIABLES.items()}
    got = {k: tuple(int(d) for d in shapes[k]) for k in weights + unknown}
    raise_on_shape_diff(want, got, "not an official PRIMAL2 checkpoint (github.com/marmotlab/PRIMAL2)", ignorable=set(ignored))
    if dtypes is not None:
        bad = sorted(f"{k}: {dtypes[k]}" for k in weights if not str(dtypes[k]).startswith(("float", "bfloat", "half")))
        if bad:
            raise ValueError(f"not an official PRIMAL2 checkpoint: non-float weights {bad}")
    return ignored


def variables_to_params(tensors: dict) -> dict:
    """``{official full name: array}`` holding exactly the 24 weights (plus any ignorable optimiser
    variables) -> the ``network_apply`` param tree of float32 arrays. ValueError naming every problem."""
    check_variables({k: np.shape(v) for k, v in tensors.items()},
                    {k: np.asarray(v).dtype.name for k, v in tensors.items() if k.startswith(SCOPE)})
    params: dict = {}
    nonfinite = []
    for name, ((layer, leaf), _) in VARIABLES.items():
        a = np.ascontiguousarray(np.asarray(tensors[SCOPE + name], dtype=np.float32))
        if not np.all(np.isfinite(a)):
            nonfinite.append(SCOPE + name)
        params.setdefault(layer, {})[leaf] = a
    if nonfinite:
        raise ValueError(f"PRIMAL2 checkpoint holds non-finite values in {nonfinite}")
    check_params(params)
    return params


def resolve_prefix(path) -> Path:
    """Accept a checkpoint prefix (``.../model-N.cptk``), one of its files (``.index``, ``.meta``,
    ``.data-*``), or a directory with a TF ``checkpoint`` state file; return the prefix."""
    p = Path(path)
    if p.is_dir():
        state = p / "checkpoint"
        if not state.is_file():
            raise ValueError(f"{p} is a directory without a TensorFlow 'checkpoint' file; pass the prefix "
                             "(e.g. DIR/model-31300.cptk)")
        m = re.search(r'^model_checkpoint_path:\s*"([^"]+)"', state.read_text(), re.M)
        if not m:
            raise ValueError(f"{state} names no model_checkpoint_path")
        p = Path(m.group(1)) if Path(m.group(1)).is_absolute() else p / m.group(1)
    name = p.name
    for suffix in (".index", ".meta"):
        if name.endswith(suffix):
            p = p.with_name(name[: -len(suffix)])
            break
    else:
        if _DATA_SUFFIX.search(name):
            p = p.with_name(_DATA_SUFFIX.sub("", name))
    index = p.with_name(p.name + ".index")
    if not index.is_file():
        raise ValueError(f"no TensorFlow checkpoint at prefix {p}: {index} does not exist")
    if not list(p.parent.glob(p.name + ".data-*")):
        raise ValueError(f"TensorFlow checkpoint {p} has an index but no {p.name}.data-* file")
    return p


def _import_tf():
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # silence TF's C++ start-up banner
    try:
        import tensorflow as tf
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("converting a TensorFlow PRIMAL2 checkpoint needs TensorFlow: "
                          "pip install 'steam_jax[tf]'") from e
    return tf


def load_tf_checkpoint(prefix) -> tuple[dict, dict]:
    """Read an official TF1 checkpoint -> ``(params, metadata)``. Needs TensorFlow."""
    prefix = resolve_prefix(prefix)
    tf = _import_tf()
    try:
        reader = tf.train.load_checkpoint(str(prefix))
        shapes = reader.get_variable_to_shape_map()
        dtypes = {k: v.name for k, v in reader.get_variable_to_dtype_map().items()}
    except Exception as e:
        raise ValueError(f"TensorFlow could not read the checkpoint {prefix}: {e}") from e
    ignored = check_variables(shapes, dtypes)
    params = variables_to_params({SCOPE + k: reader.get_tensor(SCOPE + k) for k in VARIABLES})
    meta = {"converted_from": "tensorflow", "source": prefix.name, "tensorflow_version": tf.__version__,
            "ignored_variables": len(ignored)}
    m = re.fullmatch(r"model-(\d+)\.cptk", prefix.name)
    if m:
        meta["episode"] = int(m.group(1))  # the official driver names checkpoints model-<episode>.cptk
    return params, meta


def convert_tf_checkpoint(prefix, out_path, metadata: dict | None = None) -> Path:
    """Convert an official PRIMAL2 TF1 checkpoint to the project format at ``out_path`` (atomic).

    ``prefix``: ``.../model-N.cptk`` (or one of its files, or its directory). ``metadata`` entries are
    added to the converter's own (source, tensorflow_version, ignored_variables, episode). Returns the
    output path. ValueError naming every unknown, missing, mis-shaped or non-float variable.
    """
    params, meta = load_tf_checkpoint(prefix)
    meta.update(metadata or {})
    return save_checkpoint(out_path, params, metadata=meta)
