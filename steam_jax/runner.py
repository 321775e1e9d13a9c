"""Policy x environment rollouts as one jitted function.

``rollout`` runs ONE episode to the end inside a ``lax.while_loop`` (so a ``vmap`` over episodes stops
as soon as every episode in the batch is done); ``batch_rollout`` vmaps it over a batch of tasks and
keys, and ``sweep_rollout`` additionally vmaps over a leading axis of policy params (hyper-parameter
sweeps in one compiled function).

Per step::

    obs            = observation(state, fields, last_actions)
    logits, pstate = policy.apply(params, pstate, obs, k_policy)       # (N, 5)
    actions        = select_actions(logits, k_select, mode, temperature)
    actions, fst   = filter.apply(fparams, fst, obs, logits, actions, k_filter)   # for each filter
    state, info    = env.step(env_config, state, actions)

The cost-to-go cache ``fields`` (unit BFS to each agent's current goal) is computed at reset and, in
lifelong mode, recomputed when some goal changed (``lax.cond``: no BFS on steps without arrivals).

Action filters (e.g. ``steam_jax.shields``) are duck-typed objects with ``init(obs) -> fstate``,
``apply(fparams, fstate, obs, logits, actions, key) -> (actions, fstate)`` and ``params``; the runner
does not import them.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax

from steam_jax import cost2go, env, metrics
from steam_jax.policies.base import Policy, resolve_action_mode, select_actions
from steam_jax.types import Array, EnvState, Observation, PRNGKey, Task


@struct.dataclass
class RolloutOutput:
    """Result of one episode (leading batch axes added by vmap).

    Attributes:
      final_state: EnvState after the last step.
      metrics: dict of scalars: pogema metrics (CSR, ISR, SoC, makespan, ep_length, avg_throughput) plus
        ``steps`` (steps executed), ``agent_density`` (paper's local density, averaged over agents and
        steps), ``moves`` (agent moves), ``blocked`` (blocked move attempts), ``invalid_actions``,
        ``primal2_reward`` / ``primal2_reward_stale`` (PRIMAL2's reward summed per agent over the
        episode, mean over agents; docs/primal2.md).
      positions: (T + 1, N, 2) int32 trajectory (only with ``record=True``, else shape (0, N, 2));
        rows after the episode ended repeat the final positions.
      actions: (T, N) int32 actions sent to the env (``record=True``), -1 after the end.
      policy_state: final policy state (e.g. STEAM diagnostics).
      trace: per-step ``trace(policy_state)`` stacked over T (``record`` and ``trace`` given), else None.
    """

    final_state: EnvState
    metrics: dict
    positions: Array
    actions: Array
    policy_state: Any
    trace: Any = None


def observation(state: EnvState, fields: Array, last_actions: Array) -> Observation:
    """Build the policy-facing ``Observation`` from the env state and the cost-to-go cache."""
    return Observation(
        obstacles=state.obstacles,
        positions=state.positions,
        goals=state.goals,
        fields=fields,
        active=state.active,
        last_actions=last_actions,
        step=state.step,
        next_goals=next_goals(state),
    )


def next_goals(state: EnvState) -> Array:
    """(N, 2): ``goal_queue[goal_index + 1]`` where the queue has it, else the current goal."""
    g = state.goal_queue.shape[-2]
    nxt = jnp.minimum(state.goal_index + 1, g - 1)
    queued = jnp.take_along_axis(state.goal_queue, nxt[:, None, None], axis=-2)[:, 0]
    return jnp.where((state.goal_index + 1 < g)[:, None], queued, state.goals)


def _refresh_fields(old_goals: Array, state: EnvState, fields: Array) -> Array:
    changed = jnp.any(old_goals != state.goals, axis=-1)  # (N,)

    def recompute(_):
        new = cost2go.distance_fields(state.obstacles, state.goals)
        return jnp.where(changed[:, None, None], new, fields)

    return lax.cond(jnp.any(changed), recompute, lambda _: fields, None)


def rollout(
    env_config: env.EnvConfig,
    policy: Policy,
    params: Any,
    task: Task,
    key: PRNGKey,
    *,
    filters: Sequence[Any] = (),
    filter_params: Sequence[Any] | None = None,
    action_mode: str | None = None,
    temperature: float = 1.0,
    record: bool = False,
    trace: Callable[[Any], Any] | None = None,
) -> RolloutOutput:
    """Run one episode until done (terminated or ``max_episode_steps``). Pure; jit with statics.

    Args:
      env_config: static ``EnvConfig``.
      policy: ``Policy`` (its functions are static; ``params`` are traced).
      params: the policy's params pytree (``policy.params`` for the defaults).
      task: one ``Task``.
      key: PRNG key; split per step into policy / selection / filter keys.
      filters: action filters applied in order after action selection.
      filter_params: their params (defaults to each filter's ``params``).
      action_mode: 'argmax' or 'sample'; None = the policy's ``default_action_mode`` (MAPF-GPT samples,
        greedy / LaCAM replay take the argmax). temperature: for sampling.
      record: keep the (T + 1, N, 2) trajectory and (T, N) actions.
      trace: with ``record``, a static function of the policy state whose (pytree) result after each
        step is stacked into ``RolloutOutput.trace`` with a leading axis T (e.g. STEAM diagnostics
        for pictures).
    """
    action_mode = resolve_action_mode(policy, action_mode)
    if filter_params is None:
        filter_params = tuple(f.params for f in filters)
    filter_params = tuple(filter_params)
    t_max = env_config.max_episode_steps
    r = env_config.obs_radius

    state = env.reset(env_config, task)
    n = state.positions.shape[0]
    fields = cost2go.distance_fields(state.obstacles, state.goals)
    last_actions = jnp.full((n,), -1, jnp.int32)
    key, k_init = jax.random.split(key)
    obs0 = observation(state, fields, last_actions)
    pstate = policy.init(params, obs0, k_init)
    fstates = tuple(f.init(obs0) for f in filters)

    traj_len = t_max + 1 if record else 0
    act_len = t_max if record else 0
    positions_buf = jnp.zeros((traj_len, n, 2), jnp.int32)
    actions_buf = jnp.full((act_len, n), -1, jnp.int32)
    if record:
        positions_buf = positions_buf.at[0].set(state.positions)

    trace_buf = None
    if record and trace is not None:
        trace_buf = jax.tree_util.tree_map(lambda x: jnp.zeros((t_max,) + jnp.shape(x), jnp.asarray(x).dtype), trace(pstate))
    zero = jnp.float32(0.0)
    acc0 = {"agent_density": zero, "moves": zero, "blocked": zero, "invalid_actions": zero,
            "primal2_reward": zero, "primal2_reward_stale": zero, "primal2_last": jnp.zeros((n,), jnp.float32)}

    def cond(carry):
        return ~carry[0].done

    def body(carry):
        state, fields, pstate, fstates, last_actions, key, acc, pos_buf, act_buf, tr_buf = carry
        key, k_pol, k_sel, k_fil = jax.random.split(key, 4)
        obs = observation(state, fields, last_actions)
        logits, pstate = policy.apply(params, pstate, obs, k_pol)
        actions = select_actions(logits, k_sel, action_mode, temperature)
        new_fstates = []
        for f, fp, fs, kf in zip(filters, filter_params, fstates, jax.random.split(k_fil, max(len(filters), 1))):
            actions, fs = f.apply(fp, fs, obs, logits, actions, kf)
            new_fstates.append(fs)
        density = metrics.local_agent_density(state, r)
        new_state, info = env.step(env_config, state, actions)
        if env_config.on_target == "restart":
            fields = _refresh_fields(state.goals, new_state, fields)
        # PRIMAL2's reward from what the step did (policy-agnostic; metrics.primal2_step_rewards)
        r_plain, r_stale, p2_last = metrics.primal2_step_rewards(
            info.moved, info.on_goal, state.active, ~state.done, acc["primal2_last"])
        acc = {
            "primal2_reward": acc["primal2_reward"] + jnp.sum(r_plain),
            "primal2_reward_stale": acc["primal2_reward_stale"] + jnp.sum(r_stale),
            "primal2_last": p2_last,
            "agent_density": acc["agent_density"] + density,
            "moves": acc["moves"] + jnp.sum(info.moved),
            "blocked": acc["blocked"] + jnp.sum(info.blocked),
            "invalid_actions": acc["invalid_actions"] + jnp.sum(info.invalid_action),
        }
        if record:
            pos_buf = pos_buf.at[state.step + 1].set(new_state.positions)
            act_buf = act_buf.at[state.step].set(actions)
            if tr_buf is not None:
                tr_buf = jax.tree_util.tree_map(lambda b, x: b.at[state.step].set(x), tr_buf, trace(pstate))
        return (new_state, fields, pstate, tuple(new_fstates), actions, key, acc, pos_buf, act_buf, tr_buf)

    carry = (state, fields, pstate, fstates, last_actions, key, acc0, positions_buf, actions_buf, trace_buf)
    state, fields, pstate, fstates, last_actions, key, acc, positions_buf, actions_buf, trace_buf = lax.while_loop(
        cond, body, carry
    )
    if record:  # rows after the end repeat the final positions
        positions_buf = _write_from(positions_buf, state.step + 1, state.positions)
    m = dict(metrics.episode_metrics(env_config, state))
    steps = jnp.maximum(state.step, 1).astype(jnp.float32)
    m["steps"] = state.step.astype(jnp.float32)
    m["agent_density"] = acc["agent_density"] / steps
    m["moves"] = acc["moves"]
    m["blocked"] = acc["blocked"]
    m["invalid_actions"] = acc["invalid_actions"]
    m["primal2_reward"] = acc["primal2_reward"] / n  # per-agent episode sums, averaged over agents
    m["primal2_reward_stale"] = acc["primal2_reward_stale"] / n
    return RolloutOutput(
        final_state=state, metrics=m, positions=positions_buf, actions=actions_buf, policy_state=pstate,
        trace=trace_buf,
    )


def _write_from(buf: Array, start: Array, row: Array) -> Array:
    """buf[t] = row for all t >= start (so rows after the end repeat the final positions)."""
    t = jnp.arange(buf.shape[0])
    return jnp.where((t >= start)[:, None, None], row[None], buf)


def batch_rollout(
    env_config: env.EnvConfig,
    policy: Policy,
    params: Any,
    tasks: Task,
    keys: PRNGKey,
    *,
    params_axis: int | None = None,
    **kwargs,
) -> RolloutOutput:
    """``rollout`` vmapped over a batch of tasks (leading axis B) and keys (B, ...).

    ``params`` are shared by all episodes (``params_axis=None``) or per episode (``params_axis=0``,
    e.g. plans of a centralised planner)."""
    fn = partial(rollout, env_config, policy, **kwargs)
    return jax.vmap(fn, in_axes=(params_axis, 0, 0))(params, tasks, keys)


def sweep_rollout(
    env_config: env.EnvConfig,
    policy: Policy,
    params_grid: Any,
    tasks: Task,
    keys: PRNGKey,
    **kwargs,
) -> RolloutOutput:
    """``batch_rollout`` vmapped over a leading axis P of ``params_grid`` -> outputs with axes (P, B)."""
    fn = partial(batch_rollout, env_config, policy, **kwargs)
    return jax.vmap(fn, in_axes=(0, None, None))(params_grid, tasks, keys)


def make_batch_rollout_fn(env_config, policy, **kwargs):
    """A jitted ``(params, tasks, keys) -> RolloutOutput`` for a fixed static configuration."""
    return jax.jit(partial(batch_rollout, env_config, policy, **kwargs))
