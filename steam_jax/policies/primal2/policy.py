"""PRIMAL2 as a ``steam_jax.policies.base.Policy`` (the official tester's protocol, in JAX).

Per step, for every agent at once (no loop over agents):

1. extend each agent's 30-entry position history with ``obs.positions`` and read the last distinct
   position and the stillness flag from it (:func:`history_step`), exactly the observer's contract:
   ``last_positions[k]`` is the most recent entry of agent k's history (which ends with the current
   cell) that differs from its current cell; where there is none ``still[k]`` is True and
   ``last_positions[k]`` is the current cell;
2. observation ``(maps (N, 11, 11, 11), vectors (N, 3))`` (``observe.observe_from_tables``) from
   ``obs.fields`` (never recomputed, so STEAM's corrected fields reach the cost-to-go channel 4 and
   the current-goal part of the future-occupancy channels 8-10), the next goals ``obs.next_goals`` and their fields, and the
   corridor tables computed once per episode in ``init``; agents with ``obs.active`` False (finished
   under ``on_target='finish'``) are invisible to the others;
3. the network with each agent's own LSTM state (zeros at episode start, never reset on arrival);
4. logits mapped from PRIMAL2's action order (stay, right, down, left, up) to POGEMA's (wait, up,
   down, left, right): ``pogema[:, j] = primal2[:, PRIMAL2_TO_POGEMA[j]]`` (the map is its own inverse).

Next goals: where ``obs.next_goals`` equals ``obs.goals`` (one-shot modes, the end of a goal queue:
PRIMAL2's "stay at goal") the next-goal field is ``obs.fields`` itself; where it differs (lifelong
'restart' tasks) the policy computes the unit-BFS field to the next goal itself and caches it in its
state, recomputing only for agents whose next goal changed, inside a ``while_loop`` that runs at most
once per step (under ``vmap`` over episodes it is skipped on steps where no episode needs it).

Argmax at inference, as the official tester (``default_action_mode='argmax'``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from steam_jax import cost2go, ops
from steam_jax.policies.base import Policy
from steam_jax.policies.checkpoints import REPO_CHECKPOINTS, find_default_checkpoint
from steam_jax.types import Array

#: PRIMAL2 action i is POGEMA action PRIMAL2_TO_POGEMA[i]; the map is its own inverse, so it also
#: takes POGEMA ids to PRIMAL2 ids (labels) and reorders PRIMAL2 logits into POGEMA's order.
PRIMAL2_TO_POGEMA = (0, 4, 2, 3, 1)
POGEMA_TO_PRIMAL2 = PRIMAL2_TO_POGEMA
CHECKPOINT_ENV = "STEAM_JAX_PRIMAL2_CHECKPOINT"
DEFAULT_CHECKPOINT_NAME = "primal2-cpu.msgpack"
_REPO_CHECKPOINTS = REPO_CHECKPOINTS


def to_pogema_logits(logits: Array) -> Array:
    """(..., 5) PRIMAL2-order logits -> POGEMA order."""
    return jnp.take(logits, jnp.asarray(PRIMAL2_TO_POGEMA), axis=-1)


def to_primal2_actions(actions: Array) -> Array:
    """POGEMA action ids (any shape, 0..4) -> PRIMAL2 action ids."""
    return jnp.take(jnp.asarray(POGEMA_TO_PRIMAL2, jnp.int32), jnp.asarray(actions, jnp.int32))


# ----------------------------------------------------------------------------- history


def history_start(positions: Array):
    """The history before the first observation: empty (``run`` 0), so the first :func:`history_step`
    with the start cells records exactly one entry, as ``observe.history_init`` does."""
    from steam_jax.policies.primal2.observe import history_init

    return history_init(positions)._replace(run=jnp.zeros((positions.shape[0],), jnp.int32))


def history_step(hist, prev_positions: Array, positions: Array):
    """Append this observation's cells -> ``(history, last_positions (N, 2), still (N,))``.

    ``observe.history_update`` / ``history_last`` keep the official 30-entry history reduced to
    (last distinct cell, length of the trailing run of stays, moved at all); one implementation of
    the semantics for the policy, the trainer and the tests."""
    from steam_jax.policies.primal2.observe import history_last, history_update

    hist = history_update(hist, prev_positions, positions)
    last, still = history_last(hist, positions)
    return hist, last, still


# ----------------------------------------------------------------------------- policy


@struct.dataclass
class Primal2State:
    """Per-episode policy state.

    Attributes:
      carry: LSTM ``(c, h)``, each (N, 512).
      history: ``observe.History`` (last distinct cell, trailing run of stays, moved), the official
        30-entry position history reduced to what the observer reads.
      positions: (N, 2) the cells at the previous observation (to extend the history).
      tables: the map's ``corridors.CorridorTables`` (static per episode, computed in ``init``).
      next_goals: (N, 2) the next goals ``next_fields`` was computed for.
      next_fields: (N, H, W) unit-BFS field to ``next_goals`` (used only where the next goal differs
        from the current one).
    """

    carry: Any
    history: Any
    positions: Array
    tables: Any
    next_goals: Array
    next_fields: Array


def _next_goal_fields(obs, next_goals, has_next, state):
    need = has_next & jnp.any(next_goals != state.next_goals, axis=-1)

    def refresh(nf, obstacles, goals):  # a BFS only on the steps where some agent's next goal changed
        return jnp.where(need[:, None, None], cost2go.distance_fields(obstacles, goals), nf)

    return ops.at_most_once(jnp.any(need), refresh, state.next_fields, obs.obstacles, next_goals,
                            name="primal2_next_fields")


def observe_step(obs, state):
    """The observation PRIMAL2 sees at this step and the state after it (history, next-goal cache).

    Returns ``(maps (N, 11, 11, 11), vectors (N, 3), state)``; the LSTM carry is left unchanged."""
    from steam_jax.policies.primal2.observe import observe_from_tables

    history, last, still = history_step(state.history, state.positions, obs.positions)
    next_goals = obs.goals if obs.next_goals is None else obs.next_goals
    has_next = jnp.any(next_goals != obs.goals, axis=-1)
    next_fields = _next_goal_fields(obs, next_goals, has_next, state)
    nf = jnp.where(has_next[:, None, None], next_fields, obs.fields)
    maps, vectors = observe_from_tables(state.tables, obs.obstacles, obs.positions, obs.goals, last, still,
                                        obs.fields, nf, active=obs.active)
    state = state.replace(history=history, positions=obs.positions, next_goals=next_goals, next_fields=next_fields)
    return maps, vectors, state


def init_state(obs) -> Primal2State:
    """The state at episode start: zero LSTM carry, the history filled with the start cells, the map's
    corridor tables (once per episode), no next-goal field yet."""
    from steam_jax.policies.primal2.corridors import corridor_tables
    from steam_jax.policies.primal2.network import zero_carry

    return Primal2State(
        carry=zero_carry(obs.positions.shape[0]),
        history=history_start(obs.positions),
        positions=jnp.asarray(obs.positions, jnp.int32),
        tables=corridor_tables(obs.obstacles),
        next_goals=obs.goals,  # a differing next goal triggers its BFS at the first apply
        next_fields=jnp.zeros(obs.fields.shape, jnp.float32),
    )


def default_checkpoint() -> str:
    """``$STEAM_JAX_PRIMAL2_CHECKPOINT`` if set, else the shipped ``checkpoints/primal2-cpu.msgpack``.

    ``MissingCheckpointError`` (a FileNotFoundError and a ValueError) with instructions when there is
    none (e.g. a non-editable install)."""
    return find_default_checkpoint(
        "PRIMAL2", CHECKPOINT_ENV, (DEFAULT_CHECKPOINT_NAME,), repo_dir=_REPO_CHECKPOINTS,
        how="make one (`steam-jax train-primal2`, or `steam-jax convert --from primal2 PREFIX OUT` from an "
            "official TF1 checkpoint)")


def make_primal2_policy(params, *, dtype: str = "float32", name: str = "primal2") -> Policy:
    """Build the PRIMAL2 policy.

    Args:
      params: network params (``init_params`` / ``load_checkpoint``), checked here; they become
        ``policy.params`` (traced, so a rollout compiled once serves any weights).
      dtype: 'float32' (default) or 'bfloat16' network compute (``network_apply``'s ``dtype``).
      name: for reports.
    Returns:
      ``Policy`` with ``init(params, obs, key) -> Primal2State`` and ``apply(params, state, obs, key)
      -> (logits (N, 5) POGEMA order, state)``, ``default_action_mode='argmax'``.
    """
    from steam_jax.policies.primal2.network import check_params, network_apply

    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"dtype must be 'float32' or 'bfloat16', got {dtype!r}")
    check_params(params)
    params = jax.tree_util.tree_map(jnp.asarray, params)  # one host->device copy, not per call

    def init(params, obs, key):
        del params, key
        return init_state(obs)

    def apply(params, state, obs, key):
        del key
        maps, vectors, state = observe_step(obs, state)
        logits, _, carry = network_apply(params, maps, vectors, state.carry, dtype=dtype)
        state = state.replace(carry=carry)
        return to_pogema_logits(logits).astype(jnp.float32), state

    return Policy(init=init, apply=apply, params=params, name=name, default_action_mode="argmax", dtype=dtype)


def load_primal2_policy(checkpoint: str | None = None, **kwargs) -> Policy:
    """``make_primal2_policy(load_checkpoint(checkpoint or default_checkpoint()))``."""
    from steam_jax.policies.primal2.checkpoint import load_checkpoint

    return make_primal2_policy(load_checkpoint(checkpoint or default_checkpoint()), **kwargs)
