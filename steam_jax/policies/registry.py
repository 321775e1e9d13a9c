"""Build a policy by name (used by the CLI and the evaluation configs)."""

from __future__ import annotations

from steam_jax.policies.base import Policy

POLICY_NAMES = ("greedy", "mapf-gpt", "lacam", "primal2")
#: policies without weights: a checkpoint given to them is an error, never silently ignored
NO_CHECKPOINT = ("greedy", "lacam")
#: compute dtypes of the network policies (``--dtype``); float32 is the default (published tables are
#: float32, docs/cpu_stack.md). Policies without a network have no dtype: giving one is an error.
DTYPES = ("float32", "bfloat16")
NO_DTYPE = ("greedy", "lacam")


def default_checkpoint(name: str) -> str | None:
    """The checkpoint policy ``name`` loads when none is given (None for policies without weights).

    Raises ``steam_jax.policies.checkpoints.MissingCheckpointError`` (a FileNotFoundError and a
    ValueError) naming the missing file and how to get one."""
    if name == "mapf-gpt":
        from steam_jax.policies.mapf_gpt.checkpoint import default_checkpoint as lookup
    elif name == "primal2":
        from steam_jax.policies.primal2.policy import default_checkpoint as lookup
    elif name in POLICY_NAMES:
        return None
    else:
        raise ValueError(f"unknown policy {name!r}; expected one of {POLICY_NAMES}")
    return lookup()


def make_policy(
    name: str, *, checkpoint: str | None = None, beta: float = 2.0, chunk_size: int | None = None, max_episode_steps: int = 128,
    dtype: str | None = None,
) -> Policy:
    """``greedy`` (cost-to-go descent), ``mapf-gpt`` (Flax MAPF-GPT from a project checkpoint),
    ``primal2`` (the Flax PRIMAL2 port from a project checkpoint) or ``lacam`` (the centralised expert's plan, replayed; a reference, not a decentralised policy).

    ``dtype``: network compute dtype of mapf-gpt / primal2 ('float32' or 'bfloat16'; None = float32),
    recorded in ``policy.extras['dtype']``; refused for greedy / lacam, which run no network."""
    if dtype is not None and dtype not in DTYPES:
        raise ValueError(f"unknown dtype {dtype!r}; expected one of {DTYPES}")
    if dtype is not None and name in NO_DTYPE:
        raise ValueError(f"policy {name!r} has no compute dtype (it runs no network), but --dtype {dtype} was given; "
                         "drop --dtype (or choose a network policy: mapf-gpt or primal2)")
    if checkpoint is not None and name in NO_CHECKPOINT:
        raise ValueError(f"policy {name!r} takes no checkpoint, but one was given ({checkpoint}); "
                         "drop --checkpoint (or choose a policy that loads weights, e.g. mapf-gpt)")
    if name == "greedy":
        from steam_jax.policies.greedy import make_greedy_policy

        return make_greedy_policy(beta)
    if name == "mapf-gpt":
        from steam_jax.policies import mapf_gpt

        config, params = mapf_gpt.load_checkpoint(default_checkpoint(name) if checkpoint is None else checkpoint)
        return mapf_gpt.make_mapf_gpt_policy(config, params, chunk_size=chunk_size, dtype=dtype or "float32")
    if name == "primal2":  # default: the shipped checkpoints/primal2-cpu.msgpack
        from steam_jax.policies.primal2.policy import load_primal2_policy

        return load_primal2_policy(default_checkpoint(name) if checkpoint is None else checkpoint,
                                   dtype=dtype or "float32")
    if name == "lacam":
        from steam_jax.policies.plan import make_lacam_policy

        return make_lacam_policy(max_episode_steps)
    raise ValueError(f"unknown policy {name!r}; expected one of {POLICY_NAMES}")
