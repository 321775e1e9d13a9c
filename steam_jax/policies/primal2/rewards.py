"""PRIMAL2's training reward (Damani et al. 2021, github.com/marmotlab/PRIMAL2) as episode metrics.

``primal2_step_rewards`` scores one POGEMA step for every policy (it reads only what the step did);
``primal2_reward_accumulator`` sums it over an episode into ``primal2_reward`` and
``primal2_reward_stale`` (docs/primal2.md, "Reward metrics"). Pass the accumulator to the runner
(``runner.rollout(..., accumulators=(primal2_reward_accumulator(),))``); ``evaluation.evaluate``
passes it by default, so its records carry both metrics.
"""

from __future__ import annotations

import jax.numpy as jnp

from steam_jax.metrics import Accumulator
from steam_jax.types import Array

#: PRIMAL2's rewards (``MAPFEnv`` with ``Primal2Env.give_moving_reward``): -0.3 per executed action,
#: +5 more on reaching the goal, -2 more on any non-executed action. PRIMAL2 scores a stay as a swap
#: collision with itself, so a wait costs as much as a blocked move.
PRIMAL2_MOVE, PRIMAL2_ARRIVE, PRIMAL2_STAY = -0.3, -0.3 + 5.0, -0.3 - 2.0


def primal2_step_rewards(moved: Array, arrived: Array, active: Array, live: Array, last_reward: Array):
    """PRIMAL2's per-agent reward for one POGEMA step, plain and stale.

    Args:
      moved: (N,) bool, the agent changed cell (``StepInfo.moved``).
      arrived: (N,) bool, the agent is on its goal after the step (``StepInfo.on_goal``).
      active: (N,) bool, the agent was active before the step. A finished (inactive) agent is not
        scored: PRIMAL2 removes it.
      live: () bool, the episode was not over before the step (nothing is scored after the end).
      last_reward: (N,) float32, each agent's reward at its last scored step (0 before any).
    Returns:
      (plain (N,), stale (N,), new_last_reward (N,)). Scored agents (active and live) get the step's
      reward in both: a move onto the goal +4.7, any other move -0.3, no move (wait, blocked by an
      agent, into a wall or off the map, an invalid action) -2.3, even when standing on the goal.
      A finished agent of a live episode gets 0 in ``plain`` and ``last_reward`` in ``stale``
      (PRIMAL2's one-shot ``individual_rewards`` entry, never updated after removal).
    """
    scored = active & live
    r = jnp.where(moved, jnp.where(arrived, PRIMAL2_ARRIVE, PRIMAL2_MOVE), PRIMAL2_STAY).astype(jnp.float32)
    plain = jnp.where(scored, r, 0.0)
    stale = jnp.where(scored, r, jnp.where(live, last_reward, 0.0))
    return plain, stale, jnp.where(scored, r, last_reward)


def primal2_reward_accumulator() -> Accumulator:
    """``primal2_reward`` / ``primal2_reward_stale``: PRIMAL2's reward summed per agent over the
    episode (plain / stale, see ``primal2_step_rewards``), averaged over agents."""

    def init(state):
        n = state.positions.shape[0]
        return {"primal2_last": jnp.zeros((n,), jnp.float32), "primal2_reward": jnp.float32(0.0),
                "primal2_reward_stale": jnp.float32(0.0)}

    def update(acc, state, info, actions):
        del actions
        plain, stale, last = primal2_step_rewards(info.moved, info.on_goal, state.active, ~state.done,
                                                  acc["primal2_last"])
        return {"primal2_last": last, "primal2_reward": acc["primal2_reward"] + jnp.sum(plain),
                "primal2_reward_stale": acc["primal2_reward_stale"] + jnp.sum(stale)}

    def finalize(acc, final_state):
        n = final_state.positions.shape[0]  # per-agent episode sums, averaged over agents
        return {"primal2_reward": acc["primal2_reward"] / n, "primal2_reward_stale": acc["primal2_reward_stale"] / n}

    return Accumulator(init=init, update=update, finalize=finalize, name="primal2_reward")
