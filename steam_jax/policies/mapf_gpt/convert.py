"""Official PyTorch MAPF-GPT checkpoint (.pt) -> project checkpoint (msgpack). Needs torch.

The official file is a dict with ``model`` (a state_dict, keys possibly prefixed ``_orig_mod.`` by
torch.compile) and ``model_args`` (n_layer, n_head, n_embd, block_size, vocab_size, bias, dropout);
``optimizer``/``iter_num``/``best_val_loss``/``config`` are ignored (iter_num and best_val_loss go
into the metadata). Mapping (torch Linear weight is (out, in); a Flax Dense kernel is its transpose)::

    transformer.wte.weight            [67, d]   -> wte/embedding
    transformer.wpe.weight            [256, d]  -> wpe
    transformer.h.{i}.ln_1.weight     [d]       -> h_{i}/ln_1/scale
    transformer.h.{i}.attn.c_attn.weight [3d, d] -> h_{i}/attn/c_attn/kernel (transposed)
    transformer.h.{i}.attn.c_proj.weight [d, d]  -> h_{i}/attn/c_proj/kernel (transposed)
    transformer.h.{i}.ln_2.weight     [d]       -> h_{i}/ln_2/scale
    transformer.h.{i}.mlp.c_fc.weight [4d, d]   -> h_{i}/mlp/c_fc/kernel (transposed)
    transformer.h.{i}.mlp.c_proj.weight [d, 4d] -> h_{i}/mlp/c_proj/kernel (transposed)
    transformer.ln_f.weight           [d]       -> ln_f/scale
    lm_head.weight                    [67, d]   must equal wte (tied), not stored separately
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from steam_jax.policies.mapf_gpt.checkpoint import save_checkpoint
from steam_jax.policies.mapf_gpt.model import BLOCK_SIZE, VOCAB_SIZE, GPTConfig, check_params, raise_on_shape_diff

PREFIX = "_orig_mod."


def _expected_keys(cfg: GPTConfig) -> dict[str, tuple[int, ...]]:
    d = cfg.n_embd
    keys = {
        "transformer.wte.weight": (cfg.vocab_size, d),
        "transformer.wpe.weight": (cfg.block_size, d),
        "transformer.ln_f.weight": (d,),
        "lm_head.weight": (cfg.vocab_size, d),
    }
    for i in range(cfg.n_layer):
        p = f"transformer.h.{i}."
        keys[p + "ln_1.weight"] = (d,)
        keys[p + "attn.c_attn.weight"] = (3 * d, d)
        keys[p + "attn.c_proj.weight"] = (d, d)
        keys[p + "ln_2.weight"] = (d,)
        keys[p + "mlp.c_fc.weight"] = (4 * d, d)
        keys[p + "mlp.c_proj.weight"] = (d, 4 * d)
    return keys


def config_from_model_args(model_args: dict) -> GPTConfig:
    """``ckpt['model_args']`` -> GPTConfig; rejects architectures this port does not implement."""
    if not isinstance(model_args, dict):
        raise ValueError(f"model_args must be a dict, got {type(model_args).__name__}")
    missing = [k for k in ("n_layer", "n_head", "n_embd") if k not in model_args]
    if missing:
        raise ValueError(f"model_args lacks {missing} (has {sorted(model_args)})")
    if model_args.get("bias", False):
        raise ValueError("model_args has bias=True: this port implements the bias-free MAPF-GPT only")
    vocab = int(model_args.get("vocab_size", VOCAB_SIZE))
    block = int(model_args.get("block_size", BLOCK_SIZE))
    if vocab != VOCAB_SIZE or block != BLOCK_SIZE:
        raise ValueError(f"model_args has vocab_size={vocab}, block_size={block}; the MAPF-GPT tokenizer "
                         f"needs vocab_size={VOCAB_SIZE}, block_size={BLOCK_SIZE}")
    return GPTConfig(n_layer=int(model_args["n_layer"]), n_head=int(model_args["n_head"]),
                     n_embd=int(model_args["n_embd"]), vocab_size=vocab, block_size=block)


def state_dict_to_params(state_dict: dict, cfg: GPTConfig) -> dict:
    """Map a (prefix-stripped) state_dict of numpy arrays to the Flax param tree.

    Raises ValueError listing every missing key, unexpected key and shape mismatch.
    """
    want = _expected_keys(cfg)
    got = {k: tuple(np.shape(v)) for k, v in state_dict.items()}
    # nanoGPT without flash attention registers a causal-mask buffer 'attn.bias'; it is not a weight.
    ignorable = {k for k in got if k.endswith(".attn.bias") and k.startswith("transformer.h.")}
    raise_on_shape_diff(want, got, f"state_dict does not match MAPF-GPT {cfg}", ignorable)
    sd = {k: np.asarray(v, dtype=np.float32) for k, v in state_dict.items()}
    if not np.array_equal(sd["lm_head.weight"], sd["transformer.wte.weight"]):
        raise ValueError("lm_head.weight differs from transformer.wte.weight: MAPF-GPT ties them; "
                         "this is a checkpoint of another architecture")
    params = {
        "wte": {"embedding": sd["transformer.wte.weight"]},
        "wpe": sd["transformer.wpe.weight"],
        "ln_f": {"scale": sd["transformer.ln_f.weight"]},
    }
    for i in range(cfg.n_layer):
        p = f"transformer.h.{i}."
        params[f"h_{i}"] = {
            "ln_1": {"scale": sd[p + "ln_1.weight"]},
            "attn": {"c_attn": {"kernel": np.ascontiguousarray(sd[p + "attn.c_attn.weight"].T)},
                     "c_proj": {"kernel": np.ascontiguousarray(sd[p + "attn.c_proj.weight"].T)}},
            "ln_2": {"scale": sd[p + "ln_2.weight"]},
            "mlp": {"c_fc": {"kernel": np.ascontiguousarray(sd[p + "mlp.c_fc.weight"].T)},
                    "c_proj": {"kernel": np.ascontiguousarray(sd[p + "mlp.c_proj.weight"].T)}},
        }
    check_params(cfg, params)
    return params


def strip_prefix(state_dict: dict) -> dict:
    return {(k[len(PREFIX):] if k.startswith(PREFIX) else k): v for k, v in state_dict.items()}


def load_torch_checkpoint(in_path, *, weights_only: bool = True) -> tuple[GPTConfig, dict, dict]:
    """Read an official .pt -> ``(config, params, metadata)``. Needs torch.

    ``weights_only=True`` (default) refuses arbitrary pickled objects; the official files hold only
    tensors, dicts and plain values, so they load this way.
    """
    try:
        import torch
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("converting a PyTorch checkpoint needs torch: pip install 'steam_jax[convert]'") from e
    in_path = Path(in_path)
    if not in_path.is_file():
        raise ValueError(f"checkpoint {in_path} does not exist")
    try:
        ckpt = torch.load(in_path, map_location="cpu", weights_only=weights_only)
    except Exception as e:
        raise ValueError(f"could not read {in_path} as a PyTorch checkpoint: {e}") from e
    if not isinstance(ckpt, dict) or "model" not in ckpt or "model_args" not in ckpt:
        keys = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{in_path}: expected the official MAPF-GPT layout, a dict with 'model' "
                         f"(state_dict) and 'model_args'; got {keys}")
    cfg = config_from_model_args(dict(ckpt["model_args"]))
    sd = strip_prefix({k: v.detach().cpu().float().numpy() if hasattr(v, "detach") else np.asarray(v)
                       for k, v in ckpt["model"].items()})
    params = state_dict_to_params(sd, cfg)
    meta = {"source": str(in_path.name), "converted_from": "pytorch"}
    if "iter_num" in ckpt:
        meta["iter_num"] = int(ckpt["iter_num"])
    if "best_val_loss" in ckpt:
        meta["best_val_loss"] = float(ckpt["best_val_loss"])
    meta["model_args"] = {k: v for k, v in dict(ckpt["model_args"]).items()
                          if isinstance(v, (str, int, float, bool)) or v is None}
    return cfg, params, meta


def convert_torch_checkpoint(in_path, out_path, *, weights_only: bool = True) -> tuple[GPTConfig, Path]:
    """Convert an official PyTorch ``.pt`` to the project format at ``out_path`` (atomic write).

    Returns ``(config, out_path)``. Raises ValueError naming missing/unexpected keys, shape
    mismatches or a non-MAPF-GPT architecture.
    """
    cfg, params, meta = load_torch_checkpoint(in_path, weights_only=weights_only)
    return cfg, save_checkpoint(out_path, cfg, params, metadata=meta)
