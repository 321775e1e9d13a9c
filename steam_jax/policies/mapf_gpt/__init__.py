"""MAPF-GPT in JAX/Flax: model, exact tokenizer, checkpoints, torch converter and the policy.

See docs/mapf_gpt.md. ``convert_torch_checkpoint`` imports torch lazily (only when called).
"""

from steam_jax.policies.mapf_gpt.checkpoint import (
    default_checkpoint,
    load_checkpoint,
    load_metadata,
    save_checkpoint,
)
from steam_jax.policies.mapf_gpt.convert import convert_torch_checkpoint
from steam_jax.policies.mapf_gpt.model import (
    CONFIGS,
    GPTConfig,
    MapfGPT,
    action_logits,
    apply,
    check_params,
    check_tokens,
    get_config,
    init_params,
    make_batched_forward,
    param_shapes,
    resolve_chunk_size,
)
from steam_jax.policies.mapf_gpt.policy import MapfGptSettings, make_mapf_gpt_policy, push_history
from steam_jax.policies.mapf_gpt.tokenizer import tokenize, tokenize_batch

__all__ = [
    "CONFIGS", "GPTConfig", "MapfGPT", "MapfGptSettings", "action_logits", "apply", "check_params", "check_tokens",
    "convert_torch_checkpoint", "default_checkpoint", "get_config", "init_params", "load_checkpoint", "load_metadata",
    "make_batched_forward", "make_mapf_gpt_policy", "param_shapes", "push_history", "resolve_chunk_size", "save_checkpoint",
    "tokenize", "tokenize_batch",
]
