"""Build a policy by name (used by the CLI and the evaluation configs)."""

from __future__ import annotations

from steam_jax.policies.base import Policy

POLICY_NAMES = ("greedy", "mapf-gpt", "lacam", "primal2")
#: policies without weights: a checkpoint given to them is an error, never silently ignored
NO_CHECKPOINT = ("greedy", "lacam")


def make_policy(
    name: str, *, checkpoint: str | None = None, beta: float = 2.0, chunk_size: int | None = None, max_episode_steps: int = 128
) -> Policy:
    """``greedy`` (cost-to-go descent), ``mapf-gpt`` (Flax MAPF-GPT from a project checkpoint),
    ``primal2`` (the Flax PRIMAL2 port from a project checkpoint) or ``lacam`` (the centralised expert's plan, replayed; a reference, not a decentralised policy)."""
    if checkpoint is not None and name in NO_CHECKPOINT:
        raise ValueError(f"policy {name!r} takes no checkpoint, but one was given ({checkpoint}); "
                         "drop --checkpoint (or choose a policy that loads weights, e.g. mapf-gpt)")
    if name == "greedy":
        from steam_jax.policies.greedy import make_greedy_policy

        return make_greedy_policy(beta)
    if name == "mapf-gpt":
        from steam_jax.policies import mapf_gpt

        if checkpoint is None:
            checkpoint = mapf_gpt.default_checkpoint()
        config, params = mapf_gpt.load_checkpoint(checkpoint)
        return mapf_gpt.make_mapf_gpt_policy(config, params, chunk_size=chunk_size)
    if name == "primal2":  # default: the shipped checkpoints/primal2-cpu.msgpack (ValueError if absent)
        from steam_jax.policies.primal2.policy import load_primal2_policy

        return load_primal2_policy(checkpoint)
    if name == "lacam":
        from steam_jax.policies.plan import make_lacam_policy

        return make_lacam_policy(max_episode_steps)
    raise ValueError(f"unknown policy {name!r}; expected one of {POLICY_NAMES}")
