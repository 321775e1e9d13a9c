"""Episode metrics with pogema 1.4.0's exact definitions, read from the final ``EnvState``.

The env keeps the accumulators pogema's metric wrappers keep (``streak_start``, ``arrived_step``,
``num_arrivals``), so a runner only scans ``env.step`` and calls ``episode_metrics`` at the end.
Steps are indexed s = 0..T-1, T = ``state.step`` (the episode length).

* ``finish`` (ISRMetric, CSRMetric, EpLengthMetric): ISR = fraction of agents that ever arrived,
  CSR = 1 if all did, ep_length = mean_i(s_i) + 1 with s_i the arrival step or T-1 if never.
* ``nothing`` (NonDisappear*, SumOfCostsAndMakespanMetric): ISR / CSR measured on the last step,
  ep_length = T, SoC = sum_i(s_i + 1), makespan = max_i(s_i) + 1, with s_i the start of the on-goal
  streak still running at step T-2, else T-1 (pogema quirk: an agent that leaves its goal on the
  truncation step keeps that streak start).
* ``restart`` (LifeLongAverageThroughputMetric): avg_throughput = arrivals / max_episode_steps.

All values are float32 scalars; keys are exactly the ones pogema reports for the mode.

``primal2_step_rewards`` scores one step with PRIMAL2's training reward (spec 6.4) for every policy;
the runner sums it into ``primal2_reward`` and ``primal2_reward_stale`` (docs/primal2.md, "Reward
metrics").
"""

from __future__ import annotations

import jax.numpy as jnp

from steam_jax.types import Array, EnvState

METRIC_KEYS = {
    "finish": ("ISR", "CSR", "ep_length"),
    "nothing": ("ISR", "CSR", "ep_length", "SoC", "makespan"),
    "restart": ("avg_throughput",),
}


def episode_metrics(config, state: EnvState) -> dict[str, Array]:
    """pogema's final ``infos[0]['metrics']`` for one finished episode.

    Args:
      config: static ``env.EnvConfig``.
      state: final ``EnvState`` (``done``); before the end the values describe "as if truncated now".
    Returns:
      dict of float32 scalars with the keys ``METRIC_KEYS[config.on_target]``.
    """
    f32 = jnp.float32
    t_last = jnp.maximum(state.step - 1, 0)
    n = state.positions.shape[0]
    if config.on_target == "finish":
        arrived = state.arrived_step >= 0
        solve = jnp.where(arrived, state.arrived_step, t_last)
        return {
            "ISR": jnp.mean(arrived.astype(f32)),
            "CSR": jnp.all(arrived).astype(f32),
            "ep_length": jnp.mean(solve.astype(f32)) + 1.0,
        }
    if config.on_target == "nothing":
        on_goal = jnp.all(state.positions == state.goals, axis=-1)
        solve = jnp.where(state.streak_start >= 0, state.streak_start, t_last)
        return {
            "ISR": jnp.mean(on_goal.astype(f32)),
            "CSR": jnp.all(on_goal).astype(f32),
            "ep_length": state.step.astype(f32),
            "SoC": (jnp.sum(solve) + n).astype(f32),
            "makespan": (jnp.max(solve) + 1).astype(f32),
        }
    return {"avg_throughput": jnp.sum(state.num_arrivals).astype(f32) / f32(config.max_episode_steps)}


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


def local_agent_density(state: EnvState, obs_radius: int) -> Array:
    """The paper's (Section V) local agent density at one step, a float32 scalar in [0, 1].

    rho_t = mean over agents i of (1 / (N - 1)) * #{j != i : max(|dr|, |dc|) <= obs_radius}, i.e. the
    fraction of the other agents inside i's (2r+1)^2 observation window (Chebyshev distance). Only
    active agents count and are averaged over (finished agents in 'finish' mode are invisible, as in
    pogema's windows); in 'nothing' mode, the paper's setting, all agents are active. The runner
    averages rho_t over steps; the paper then averages over episodes.

    This differs from pogema's ``AgentsDensityWrapper``, which per agent divides the number of
    occupied cells in its window (self included) by the number of non-obstacle cells in the window
    (off-map cells beyond the border ring count as free), and inherits the soft-collision occupancy
    quirk (a cell entered by agent k right after agent j > k left it reads as empty).

    Args:
      state: ``EnvState``.
      obs_radius: r (static int).
    """
    p = state.positions
    n = p.shape[0]
    d = jnp.max(jnp.abs(p[:, None, :] - p[None, :, :]), axis=-1)  # (N, N) Chebyshev
    act = state.active
    near = (d <= obs_radius) & act[None, :] & ~jnp.eye(n, dtype=bool)
    per_agent = jnp.sum(near, axis=1).astype(jnp.float32) / jnp.float32(max(n - 1, 1))
    num_act = jnp.sum(act)
    return jnp.where(num_act > 0, jnp.sum(jnp.where(act, per_agent, 0.0)) / jnp.maximum(num_act, 1), 0.0)
