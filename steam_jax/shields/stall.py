"""Stall escape: an off-goal agent that has not moved for k steps takes a random valid move.

The cheapest remedy for the head-on and queue deadlocks of agent-blind policies. Works with
or without the CS-PIBT shield; with the shield, put it *before* the shield in the filter tuple so the
shield (ordering 'action') makes the random move collision-free.

Rules (per agent, per step, all vectorised):

* ``stalled`` counts consecutive steps at which the agent did not move while active and off its goal;
  it resets when the agent moves, sits on its goal, or is inactive. The first step counts as a move
  (there is no previous position yet).
* When ``stalled >= k`` the chosen action is replaced by a move drawn uniformly (seeded ``key``)
  among the 4 moves that stay on the map and off obstacles, preferring cells no active agent occupies
  now; if every valid move leads to an occupied cell one of those is drawn; with no valid move the
  action is kept. The counter is not reset by the escape itself: if the move is blocked the agent tries
  a new random move at the next step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from steam_jax.shields.base import ActionFilter
from steam_jax.shields.cs_pibt import candidate_cells
from steam_jax.types import Array, PRNGKey


@struct.dataclass
class StallState:
    """Per-episode memory of the stall escape.

    Attributes:
      prev_positions: (N, 2) int32, positions at the previous step (-1 before the first).
      stalled: (N,) int32, consecutive off-goal steps without moving.
      num_escapes: () int32, agent-steps where a random move was substituted.
    """

    prev_positions: Array
    stalled: Array
    num_escapes: Array


def update_stalled(stalled: Array, prev_positions: Array, positions: Array, goals: Array, active: Array) -> Array:
    """(N,) int32 new counters (see the module docstring)."""
    moved = jnp.any(positions != prev_positions, axis=-1)
    on_goal = jnp.all(positions == goals, axis=-1)
    return jnp.where(moved | on_goal | ~active, 0, stalled + 1).astype(jnp.int32)


def random_valid_moves(obstacles: Array, positions: Array, active: Array, key: PRNGKey) -> tuple[Array, Array]:
    """A uniformly random move (1..4) per agent, preferring cells not occupied by an active agent.

    Returns:
      moves (N,) int32 and has_move (N,) bool (False: no valid move at all).
    """
    n = positions.shape[0]
    h, w = obstacles.shape
    cells, valid = candidate_cells(obstacles, positions)
    cells, valid = cells[:, 1:], valid[:, 1:]
    occ = jnp.zeros((h * w,), bool).at[jnp.where(active, positions[:, 0] * w + positions[:, 1], h * w)].set(
        True, mode="drop")
    free = valid & ~occ[cells[..., 0] * w + cells[..., 1]]
    pool = jnp.where(jnp.any(free, axis=-1, keepdims=True), free, valid)
    u = jax.random.uniform(key, (n, 4))
    pick = jnp.argmax(jnp.where(pool, u, -1.0), axis=-1)
    return (pick + 1).astype(jnp.int32), jnp.any(pool, axis=-1)


def make_stall_escape(k: int = 3, prefer_free: bool = True):
    """Stall escape as an :class:`~steam_jax.shields.base.ActionFilter`.

    Args:
      k: steps without moving before the escape (``params = {'k': k}``, traced), k >= 1.
      prefer_free: draw among moves into currently free cells first (static).
    """
    if int(k) != k or k < 1:
        raise ValueError(f"stall escape k must be an integer >= 1, got {k!r}")

    def init(fparams, obs, key):
        del fparams, key
        n = obs.positions.shape[0]
        return StallState(
            prev_positions=jnp.full((n, 2), -1, jnp.int32),
            stalled=jnp.zeros((n,), jnp.int32),
            num_escapes=jnp.int32(0),
        )

    def apply(fparams, fstate, obs, logits, actions, key):
        del logits
        stalled = update_stalled(fstate.stalled, fstate.prev_positions, obs.positions, obs.goals, obs.active)
        occupied_for = obs.active if prefer_free else jnp.zeros_like(obs.active)
        moves, has_move = random_valid_moves(obs.obstacles, obs.positions, occupied_for, key)
        escape = (stalled >= fparams["k"]) & has_move & obs.active
        out = jnp.where(escape, moves, actions).astype(jnp.int32)
        new = StallState(
            prev_positions=obs.positions.astype(jnp.int32),
            stalled=stalled,
            num_escapes=fstate.num_escapes + jnp.sum(escape).astype(jnp.int32),
        )
        return out, new

    return ActionFilter(init=init, apply=apply, params={"k": jnp.int32(k)}, name=f"stall{int(k)}")
