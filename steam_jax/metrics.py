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

Per-step quantities are :class:`Accumulator` objects (in the spirit of gymnax's ``LogWrapper``):
the runner folds every one it is given over the episode and merges their ``finalize`` dicts into
``RolloutOutput.metrics``, so a new metric needs no change to the runner. ``step_counters`` is the
one the runner always runs (local agent density, moves, blocked moves, invalid actions); PRIMAL2's
training reward is ``steam_jax.policies.primal2.rewards.primal2_reward_accumulator``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import jax.numpy as jnp

from steam_jax.types import Array, EnvState, StepInfo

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


@dataclass(frozen=True, eq=False)
class Accumulator:
    """A per-step quantity folded over one episode (vmap for batches), then turned into metrics.

    ::

        acc = accumulator.init(state)                           # at reset
        acc = accumulator.update(acc, state, info, actions)     # after every step of the episode
        metrics.update(accumulator.finalize(acc, final_state))  # at the end

    ``state`` is the ``EnvState`` the step started from (what the agents saw), ``info`` the step's
    ``StepInfo`` (what it did: ``moved``, ``blocked``, ``on_goal`` ... (N,) bool), ``actions`` the (N,)
    int32 actions sent to the env; ``final_state`` is the last ``EnvState``. ``update`` runs only for
    the steps the episode plays (a vmapped batch keeps finished episodes' accumulators unchanged).
    ``acc`` is any pytree; ``finalize`` returns ``{name: scalar array}``, names that must not clash
    with the other metrics. Compared and hashed by identity (``eq=False``), like the action filters.

    Attributes:
      init: ``init(state) -> acc``.
      update: ``update(acc, state, info, actions) -> acc``.
      finalize: ``finalize(acc, final_state) -> dict`` of scalars.
      name: for reports and messages.
    """

    init: Callable[[EnvState], Any]
    update: Callable[[Any, EnvState, StepInfo, Array], Any]
    finalize: Callable[[Any, EnvState], dict]
    name: str = "accumulator"


def step_counters(obs_radius: int) -> Accumulator:
    """The runner's built-in per-step metrics: ``agent_density`` (the paper's local density,
    ``local_agent_density`` averaged over the episode's steps), ``moves`` (agent moves),
    ``blocked`` (blocked move attempts) and ``invalid_actions``, summed over agents and steps."""
    f32 = jnp.float32

    def init(state):
        del state
        return {"agent_density": f32(0.0), "blocked": f32(0.0), "invalid_actions": f32(0.0), "moves": f32(0.0)}

    def update(acc, state, info, actions):
        del actions
        return {
            "agent_density": acc["agent_density"] + local_agent_density(state, obs_radius),
            "moves": acc["moves"] + jnp.sum(info.moved),
            "blocked": acc["blocked"] + jnp.sum(info.blocked),
            "invalid_actions": acc["invalid_actions"] + jnp.sum(info.invalid_action),
        }

    def finalize(acc, final_state):
        steps = jnp.maximum(final_state.step, 1).astype(f32)
        return {"agent_density": acc["agent_density"] / steps, "moves": acc["moves"], "blocked": acc["blocked"],
                "invalid_actions": acc["invalid_actions"]}

    return Accumulator(init=init, update=update, finalize=finalize, name="step_counters")
