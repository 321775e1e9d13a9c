"""Greedy cost-to-go policy: the honest, training-free baseline.

``logits[a] = -beta * (J(next(p, a)) - J(p))`` with ``J = obs.fields`` (so STEAM's corrected fields
steer it too). A move into an obstacle or off the map leaves the agent in place in POGEMA, so it gets
the same logit as waiting. It does not see other agents.
"""

from __future__ import annotations

import jax.numpy as jnp

from steam_jax import cost2go
from steam_jax.policies.base import Policy, stateless_init


def greedy_logits(obs, beta=2.0):
    """(N, 5) float32 logits for one episode."""
    nxt = cost2go.next_cells(obs.obstacles, obs.positions)  # (N, 5, 2)
    j_next = cost2go.field_at(obs.fields, nxt)
    j_here = j_next[:, :1]
    drop = j_here - j_next
    # Unreachable successors cannot happen on a valid task (the whole component is finite), but keep
    # logits finite regardless: treat them as "no progress".
    drop = jnp.where(jnp.isfinite(drop), drop, 0.0)
    return (beta * drop).astype(jnp.float32)


def make_greedy_policy(beta: float = 2.0) -> Policy:
    """Greedy policy; ``params = {'beta': beta}`` is traced."""

    def apply(params, state, obs, key):
        del key
        return greedy_logits(obs, params["beta"]), state

    return Policy(init=stateless_init, apply=apply, params={"beta": jnp.float32(beta)}, name="greedy")
