"""MAPF-GPT as a ``steam_jax.policies.base.Policy``.

State: the 5-step action history ``(N, 5) int32`` (oldest first, -1 = 'n'). Every ``apply`` first
pushes ``obs.last_actions`` (the actions *chosen* at the previous step, -1 before the first step, as
the official HEAD inference records them), then tokenizes from ``obs.fields`` (never recomputed, so
STEAM's corrected fields reach the model), runs the network and returns the 5 action logits.

Under ``vmap`` over episodes the forward pass merges all episodes' agents into one chunked batch
(``model.make_batched_forward``), so memory stays bounded by ``chunk_size`` sequences at a time.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from steam_jax.policies.base import Policy
from steam_jax.policies.mapf_gpt.model import (
    CONFIGS,
    DEFAULT_CHUNK_SIZE,
    GPTConfig,
    NUM_ACTIONS,
    check_params,
    get_config,
    make_batched_forward,
    resolve_chunk_size,
)
from steam_jax.policies.mapf_gpt.tokenizer import NUM_HISTORY, VARIANTS, _tokenize


@dataclass(frozen=True)
class MapfGptSettings:
    """What a MAPF-GPT policy was built with (its ``Policy.config``; the dtype is ``Policy.dtype``).

    Attributes:
      model: the network's ``GPTConfig``.
      variant: tokenizer neighbour selection, 'inference' or 'training'.
      chunk_size: sequences per forward chunk.
    """

    model: GPTConfig
    variant: str
    chunk_size: int


def push_history(history, last_actions):
    """(N, 5), (N,) -> (N, 5): drop the oldest entry, append ``last_actions`` (-1 stays 'n')."""
    last = jnp.where((last_actions >= 0) & (last_actions < NUM_ACTIONS), last_actions, -1)
    return jnp.concatenate([history[:, 1:], last[:, None].astype(jnp.int32)], axis=1)


def make_mapf_gpt_policy(config, params, *, variant: str = "inference",
                         chunk_size: int | None = DEFAULT_CHUNK_SIZE, dtype: str = "float32",
                         name: str | None = None) -> Policy:
    """Build the policy.

    Args:
      config: GPTConfig or name ('2M', '6M', '85M').
      params: param tree matching ``config`` (checked here); they become ``policy.params`` (traced).
      variant: tokenizer neighbour selection, 'inference' (official HEAD) or 'training'.
      chunk_size: sequences per forward chunk (static); None = 8 on CPU, 512 on accelerators.
      dtype: 'float32' or 'bfloat16' matmul compute.
    Returns:
      ``Policy`` with ``init(params, obs, key) -> history (N, 5)`` and
      ``apply(params, history, obs, key) -> (logits (N, 5) float32, history)``.
    """
    cfg = get_config(config)
    check_params(cfg, params)
    params = jax.tree_util.tree_map(jnp.asarray, params)  # one host->device copy, not per call
    if variant not in VARIANTS:
        raise ValueError(f"unknown tokenizer variant {variant!r}; expected one of {VARIANTS}")
    chunk_size = resolve_chunk_size(chunk_size)
    forward = make_batched_forward(cfg, chunk_size=chunk_size, dtype=dtype)

    def init(params, obs, key):
        del params, key
        return jnp.full((obs.positions.shape[0], NUM_HISTORY), -1, jnp.int32)

    def apply(params, state, obs, key):
        del key
        history = push_history(state, obs.last_actions)
        tokens = _tokenize(obs.obstacles, obs.positions, obs.goals, obs.fields, history, obs.active, variant)
        logits = forward(params, tokens)[:, :NUM_ACTIONS]
        return logits.astype(jnp.float32), history

    known = [k for k, v in CONFIGS.items() if v == cfg]
    label = name or (f"mapf-gpt-{known[0]}" if known else f"mapf-gpt-{cfg.n_layer}L{cfg.n_head}H{cfg.n_embd}")
    # The official inference samples (do_sample=True, temperature 1): that is how MAPF-GPT is meant to act.
    return Policy(init=init, apply=apply, params=params, name=label, dtype=dtype,
                  config=MapfGptSettings(model=cfg, variant=variant, chunk_size=chunk_size),
                  default_action_mode="sample")
