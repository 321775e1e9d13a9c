"""Policy x environment rollouts as one jitted function.

``rollout`` runs ONE episode to the end inside a ``lax.while_loop``; ``batch_rollout`` is its ``vmap``
over a batch of tasks and keys (one loop until every episode in the batch is done, the vmapped step
inside it: the same values as ``vmap(rollout)``, traced in a fraction of the time), and
``sweep_rollout`` additionally runs a leading axis of policy params (hyper-parameter sweeps in one
compiled function).

Per step::

    obs            = observation(state, fields, last_actions)
    logits, pstate = policy.apply(params, pstate, obs, k_policy)       # (N, 5)
    actions        = select_actions(logits, k_select, mode, temperature)
    actions, fst   = filter.apply(fparams, fst, obs, logits, actions, k_filter)   # for each filter
    new_state, info = env.step(env_config, state, actions)
    acc            = accumulator.update(acc, state, info, actions)       # for each accumulator
    state          = new_state

The cost-to-go cache ``fields`` (unit BFS to each agent's current goal) is computed at reset and, in
lifelong mode, recomputed when some goal changed (``ops.at_most_once``: batched too, no BFS on steps
without arrivals).

Action filters (e.g. ``steam_jax.shields``) are duck-typed objects with ``init(fparams, obs, key) ->
fstate``, ``apply(fparams, fstate, obs, logits, actions, key) -> (actions, fstate)`` and ``params``
(``shields/base.py``); the runner does not import them.

Metrics: pogema's ``metrics.episode_metrics`` of the final state, ``steps``, and the ``finalize`` dict
of every accumulator (``metrics.Accumulator``): the built-in ``metrics.step_counters``, then those the
caller passes (``accumulators=``), e.g. PRIMAL2's reward
(``steam_jax.policies.primal2.rewards.primal2_reward_accumulator``).
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax

from steam_jax import cost2go, env, metrics, ops
from steam_jax.policies.base import Policy, resolve_action_mode, select_actions
from steam_jax.types import Array, EnvState, Observation, PRNGKey, Task


@struct.dataclass
class RolloutOutput:
    """Result of one episode (leading batch axes added by vmap).

    Attributes:
      final_state: EnvState after the last step (positions (N, 2), ...).
      metrics: dict of float32 scalars: pogema metrics (CSR, ISR, SoC, makespan, ep_length,
        avg_throughput, as the on_target mode defines them) plus ``steps`` (steps executed),
        ``agent_density`` (paper's local density, averaged over agents and steps), ``moves`` (agent
        moves), ``blocked`` (blocked move attempts), ``invalid_actions`` (``metrics.step_counters``)
        and those of the caller's accumulators (e.g. ``primal2_reward`` / ``primal2_reward_stale``).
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

    def recompute(f, obstacles, goals):
        return jnp.where(changed[:, None, None], cost2go.distance_fields(obstacles, goals), f)

    return ops.at_most_once(jnp.any(changed), recompute, fields, state.obstacles, state.goals, name="refresh_fields")


@struct.dataclass
class RolloutCarry:
    """The state of ``rollout``'s loop over the steps of one episode.

    Attributes:
      env_state: ``EnvState`` before the next step.
      fields: (N, H, W) float32 cost-to-go to each agent's current goal (the observation's cache).
      policy_state: the policy's state.
      filter_states: one state per action filter.
      last_actions: (N,) int32 actions sent at the previous step (-1 before the first).
      key: PRNG key, split per step.
      accumulators: one state per accumulator (the built-in ``metrics.step_counters`` first).
      positions: (T + 1, N, 2) int32 trajectory buffer (``record``; else (0, N, 2)).
      actions: (T, N) int32 action buffer (``record``; else (0, N)).
      trace: stacked ``trace(policy_state)`` buffers (``record`` and ``trace``), else None.
    """

    env_state: EnvState
    fields: Array
    policy_state: Any
    filter_states: tuple
    last_actions: Array
    key: PRNGKey
    accumulators: tuple
    positions: Array
    actions: Array
    trace: Any = None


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
    accumulators: Sequence[metrics.Accumulator] = (),
) -> RolloutOutput:
    """Run one episode until done (terminated or ``max_episode_steps``). Pure; jit with statics.

    Args:
      env_config: static ``EnvConfig``.
      policy: ``Policy`` (its functions are static; ``params`` are traced).
      params: the policy's params pytree (``policy.params`` for the defaults).
      task: one ``Task``: obstacles (H, W) bool, starts (N, 2) int32, goals (N, G, 2) int32.
      key: PRNG key; split per step into policy / selection / filter keys.
      filters: action filters applied in order after action selection.
      filter_params: their params (defaults to each filter's ``params``).
      action_mode: 'argmax' or 'sample'; None = the policy's ``default_action_mode`` (MAPF-GPT samples,
        greedy / LaCAM replay take the argmax). temperature: for sampling.
      record: keep the (T + 1, N, 2) trajectory and (T, N) actions.
      trace: with ``record``, a static function of the policy state whose (pytree) result after each
        step is stacked into ``RolloutOutput.trace`` with a leading axis T (e.g. STEAM diagnostics
        for pictures).
      accumulators: extra per-step metrics (``metrics.Accumulator``), folded over the episode after
        the built-in ``metrics.step_counters``; their ``finalize`` dicts join ``metrics``.
    Returns:
      ``RolloutOutput`` of the episode.

    Bad input raises ValueError before anything is compiled: an env whose ``max_episode_steps``
    differs from ``policy.episode_steps`` (or ``on_target`` from ``policy.on_target``), a wrong
    number of filter params, and, when the arguments are concrete (called outside ``jit``), an
    invalid task (``env.check_task``) or params (``policy.check_params``).
    """
    action_mode = resolve_action_mode(policy, action_mode)
    if filter_params is None:
        filter_params = tuple(f.params for f in filters)
    filter_params = tuple(filter_params)
    check_static(env_config, policy, filters, filter_params, accumulators)
    _check_key(key, (2,), "key must be one raw PRNG key of shape (2,) (e.g. jax.random.PRNGKey(0))",
               "; batch_rollout takes a batch of keys")
    if _concrete(task):
        env.check_task(env_config, task)
    if _concrete(params):
        _check_params(policy, params)
    ep = _Episode(env_config, policy, filters, filter_params, action_mode, temperature, record, trace, accumulators)
    carry = lax.while_loop(lambda c: ~c.env_state.done, lambda c: ep.step(params, c), ep.init(params, task, key))
    return ep.finish(carry)


@dataclasses.dataclass(frozen=True)
class _Episode:
    """``rollout`` in three pure parts over one episode: ``init(params, task, key) -> RolloutCarry``,
    ``step(params, carry) -> carry`` (one env step) and ``finish(carry) -> RolloutOutput``, so that
    ``batch_rollout`` can run its loop outside the ``vmap`` (see there)."""

    env_config: env.EnvConfig
    policy: Policy
    filters: tuple
    filter_params: tuple
    action_mode: str
    temperature: float
    record: bool
    trace: Any
    accumulators: tuple

    @property
    def accs(self):
        return (metrics.step_counters(self.env_config.obs_radius), *self.accumulators)

    def init(self, params, task: Task, key) -> RolloutCarry:
        t_max = self.env_config.max_episode_steps
        state = env.reset(self.env_config, task)
        n = state.positions.shape[0]
        fields = cost2go.distance_fields(state.obstacles, state.goals)
        last_actions = jnp.full((n,), -1, jnp.int32)
        key, k_init = jax.random.split(key)
        obs0 = observation(state, fields, last_actions)
        pstate, fstates = init_states(self.policy, params, self.filters, self.filter_params, obs0, k_init)
        positions_buf = jnp.zeros((t_max + 1 if self.record else 0, n, 2), jnp.int32)
        actions_buf = jnp.full((t_max if self.record else 0, n), -1, jnp.int32)
        if self.record:
            positions_buf = positions_buf.at[0].set(state.positions)
        trace_buf = None
        if self.record and self.trace is not None:
            trace_buf = jax.tree_util.tree_map(lambda x: jnp.zeros((t_max,) + jnp.shape(x), jnp.asarray(x).dtype),
                                               self.trace(pstate))
        return RolloutCarry(env_state=state, fields=fields, policy_state=pstate, filter_states=fstates,
                            last_actions=last_actions, key=key, accumulators=tuple(a.init(state) for a in self.accs),
                            positions=positions_buf, actions=actions_buf, trace=trace_buf)

    def step(self, params, c: RolloutCarry) -> RolloutCarry:
        state = c.env_state
        # a finished episode (stepped only beside running ones in a batch, its result dropped) shows
        # no active agent, so a policy's held state stays as it is (ops.held_leaves)
        obs = observation(state, c.fields, c.last_actions)
        obs = obs.replace(active=obs.active & ~state.done)
        actions, pstate, new_fstates, key = decide(self.policy, params, c.policy_state, self.filters, self.filter_params,
                                                   c.filter_states, obs, c.key, self.action_mode, self.temperature)
        new_state, info = env.step(self.env_config, state, actions)
        fields = c.fields
        if self.env_config.on_target == "restart":
            fields = _refresh_fields(state.goals, new_state, fields)
        acc_states = tuple(a.update(s, state, info, actions) for a, s in zip(self.accs, c.accumulators))
        pos_buf, act_buf, tr_buf = c.positions, c.actions, c.trace
        if self.record:
            pos_buf = pos_buf.at[state.step + 1].set(new_state.positions)
            act_buf = act_buf.at[state.step].set(actions)
            if tr_buf is not None:
                tr_buf = jax.tree_util.tree_map(lambda b, x: b.at[state.step].set(x), tr_buf, self.trace(pstate))
        return RolloutCarry(env_state=new_state, fields=fields, policy_state=pstate, filter_states=new_fstates,
                            last_actions=actions, key=key, accumulators=acc_states, positions=pos_buf,
                            actions=act_buf, trace=tr_buf)

    def finish(self, carry: RolloutCarry) -> RolloutOutput:
        state, positions_buf = carry.env_state, carry.positions
        if self.record:  # rows after the end repeat the final positions
            positions_buf = _write_from(positions_buf, state.step + 1, state.positions)
        m = dict(metrics.episode_metrics(self.env_config, state))
        m["steps"] = state.step.astype(jnp.float32)
        for a, s in zip(self.accs, carry.accumulators):
            out = a.finalize(s, state)
            clash = sorted(set(out) & set(m))
            if clash:
                raise ValueError(f"accumulator {a.name!r} reports metric(s) {clash}, which another metric already has")
            m.update(out)
        return RolloutOutput(
            final_state=state, metrics=m, positions=positions_buf, actions=carry.actions,
            policy_state=carry.policy_state, trace=carry.trace,
        )


def init_states(policy: Policy, params, filters, filter_params, obs: Observation, key: PRNGKey):
    """The policy's and the filters' states at the start of an episode: ``(policy.init(params, obs,
    key), (filters[k].init(filter_params[k], obs, fold_in(key, k + 1)), ...))``."""
    pstate = policy.init(params, obs, key)
    fstates = tuple(f.init(fp, obs, jax.random.fold_in(key, k + 1)) for k, (f, fp) in enumerate(zip(filters, filter_params)))
    return pstate, fstates


def decide(policy: Policy, params, pstate, filters, filter_params, fstates, obs: Observation, key: PRNGKey,
           action_mode: str, temperature: float = 1.0):
    """One step's actions: the policy's logits, action selection, then the filters in order.

    ``key`` is split into the next step's key and this step's policy / selection / filter keys.
    Returns ``(actions (N,) int32, policy state, filter states, next key)``; every driver of an
    episode (``rollout``, ``toolbox``) uses it, so they share the key schedule."""
    key, k_pol, k_sel, k_fil = jax.random.split(key, 4)
    logits, pstate = policy.apply(params, pstate, obs, k_pol)
    actions = select_actions(logits, k_sel, action_mode, temperature)
    new_fstates = []
    for f, fp, fs, kf in zip(filters, filter_params, fstates, jax.random.split(k_fil, max(len(filters), 1))):
        actions, fs = f.apply(fp, fs, obs, logits, actions, kf)
        new_fstates.append(fs)
    return actions, pstate, tuple(new_fstates), key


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
    """``rollout`` vmapped over a batch of B episodes: ``tasks`` with a leading axis B (obstacles
    (B, H, W), starts (B, N, 2), goals (B, N, G, 2); ``tasks.batch_tasks`` pads maps to one shape) and
    keys (B, 2). Returns a ``RolloutOutput`` whose leaves have a leading axis B (metrics (B,)).

    ``params`` are shared by all episodes (``params_axis=None``) or per episode (``params_axis=0``,
    e.g. plans of a centralised planner). ``kwargs``: those of ``rollout``, and ``chunk``: episodes per
    sequential chunk inside the call (``resolve_chunk``; default ``'auto'``: chunks sized to a CPU's
    caches, none on an accelerator; ``None``: the whole batch at once). Unequal batch sizes are a
    ValueError naming them; concrete tasks and params are checked as in ``rollout``."""
    batch_rollout_checks(env_config, policy, params, tasks, keys, params_axis=params_axis)
    return _batched_episodes(env_config, policy, params, tasks, keys, params_axis, **kwargs)


# 'auto' chunks keep one chunk's cost-to-go fields (lanes x N x H x W float32) within this many bytes
# on a CPU, about what its caches hold: past that the batched step's passes over the (lanes, ...)
# arrays run from memory (experiments/results/steam_cost.md, "Chunked batches").
AUTO_CHUNK_BYTES = 2**24


def resolve_chunk(chunk, lanes_per_episode: int, batch: int, num_agents: int, map_shape) -> int | None:
    """Episodes per chunk of a batched rollout (``None``: the whole batch at once).

    ``chunk``: ``None`` (no chunking), an int >= 1, or ``'auto'``: on a CPU, the largest power of two
    of episodes whose lanes (``lanes_per_episode`` per episode: the settings of a sweep) hold at most
    ``AUTO_CHUNK_BYTES`` of float32 cost-to-go fields (``num_agents`` x ``map_shape`` per lane); on an
    accelerator no chunking (its parallelism wants the whole batch)."""
    if chunk is None:
        return None
    if chunk == "auto":
        if jax.default_backend() != "cpu":
            return None
        per_episode = 4 * int(num_agents) * int(np.prod(map_shape)) * max(int(lanes_per_episode), 1)
        fit = max(1, AUTO_CHUNK_BYTES // max(per_episode, 1))
        chunk = 1 << (fit.bit_length() - 1)
    elif isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk must be None, 'auto' or an int >= 1 (episodes per chunk), got {chunk!r}")
    return None if int(chunk) >= batch else int(chunk)


def _batched_episodes(env_config, policy, params, tasks, keys, params_axis, *, grid=False, filters=(),
                      filter_params=None, action_mode=None, temperature=1.0, record=False, trace=None,
                      accumulators=(), chunk="auto"):
    """The loop of ``vmap(rollout)`` written out: one ``while any episode is running`` loop around
    the vmapped step, finished episodes kept as they are (what ``vmap`` of a ``while_loop`` does).
    The same values; but vmap batches the step once, where batching the loop of ``rollout`` batches
    its body two or three times (a fixpoint over the carry) and every loop nested in it as often.
    ``grid``: one more leading axis P of ``params`` (``sweep_rollout``), carried by the same loop.

    ``chunk`` (``resolve_chunk``): the B episodes run as ceil(B / chunk) chunks, one after the other
    (``lax.map``), the last padded with copies of the last episode whose results are dropped. Each
    episode's values do not depend on the chunking (tested); a chunk's arrays stay in cache."""
    action_mode = resolve_action_mode(policy, action_mode)
    filter_params = tuple(f.params for f in filters) if filter_params is None else tuple(filter_params)
    check_static(env_config, policy, filters, filter_params, accumulators)
    ep = _Episode(env_config, policy, tuple(filters), filter_params, action_mode, temperature, record, trace,
                  tuple(accumulators))
    init, step, finish = (jax.vmap(ep.init, in_axes=(params_axis, 0, 0)), jax.vmap(ep.step, in_axes=(params_axis, 0)),
                          jax.vmap(ep.finish))
    if grid:
        init, step, finish = (jax.vmap(init, in_axes=(0, None, None)), jax.vmap(step, in_axes=(0, 0)),
                              jax.vmap(finish))

    def run(params, tasks, keys):
        def body(c):
            new = step(params, c)
            done = c.env_state.done
            # a leaf the step passes through unchanged (the same traced value) needs no select, nor does
            # a held one (ops.held_leaves): a finished episode's step sees no active agent
            return jax.tree_util.tree_map(
                lambda n, o, h: n if (n is o or h) else jnp.where(done.reshape(done.shape + (1,) * (jnp.ndim(n) - done.ndim)), o, n),
                new, c, ops.held_leaves(new))

        carry = lax.while_loop(lambda c: jnp.any(~c.env_state.done), body, init(params, tasks, keys))
        return finish(carry)

    b = int(jnp.shape(keys)[0])
    leaves = jax.tree_util.tree_leaves(params)
    lanes = int(leaves[0].shape[0]) if grid and leaves else 1  # a sweep's settings run beside each episode
    size = resolve_chunk(chunk, lanes, b, tasks.starts.shape[-2], tasks.obstacles.shape[-2:])
    if size is None:
        return run(params, tasks, keys)
    n_chunks = -(-b // size)
    size = -(-b // n_chunks)  # balanced chunks: the padding is below one episode per chunk
    pad = n_chunks * size - b

    def split(x):
        x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]) if pad else x
        return x.reshape((n_chunks, size) + x.shape[1:])

    per_episode = params_axis == 0
    xs = (jax.tree_util.tree_map(split, tasks), split(keys), jax.tree_util.tree_map(split, params) if per_episode else None)
    out = lax.map(lambda x: run(x[2] if per_episode else params, x[0], x[1]), xs)

    def join(x):  # (C, [P,] size, ...) -> ([P,] B, ...)
        if grid:
            x = jnp.moveaxis(x, 0, 1)
            return x.reshape((x.shape[0], n_chunks * size) + x.shape[3:])[:, :b]
        return x.reshape((n_chunks * size,) + x.shape[2:])[:b]

    return jax.tree_util.tree_map(join, out)


def sweep_rollout(
    env_config: env.EnvConfig,
    policy: Policy,
    params_grid: Any,
    tasks: Task,
    keys: PRNGKey,
    **kwargs,
) -> RolloutOutput:
    """``batch_rollout`` vmapped over a leading axis P of ``params_grid`` (e.g. from
    ``sweep.make_param_grid``) -> outputs with axes (P, B) (metrics (P, B))."""
    sizes = {tuple(jnp.shape(x))[:1] for x in jax.tree_util.tree_leaves(params_grid)}
    if len(sizes) > 1 or sizes == {()}:
        raise ValueError("params_grid must carry one leading axis P (the settings) on every leaf, got leading "
                         f"shapes {sorted(sizes)}; build it with steam_jax.sweep.make_param_grid")
    batch_rollout_checks(env_config, policy, params_grid, tasks, keys)  # the whole grid's params, when concrete
    return _batched_episodes(env_config, policy, params_grid, tasks, keys, None, grid=True, **kwargs)


def make_batch_rollout_fn(env_config, policy, **kwargs):
    """A jitted ``(params, tasks, keys) -> RolloutOutput`` (``batch_rollout``) for a fixed static
    configuration. Each call first checks its arguments on the host (tasks, batch sizes, params;
    see ``batch_rollout``); ``.lower`` and ``.jitted`` are the jitted function's, unchecked."""
    jitted = jax.jit(partial(batch_rollout, env_config, policy, **kwargs))

    def run(params, tasks, keys):
        batch_rollout_checks(env_config, policy, params, tasks, keys, params_axis=kwargs.get("params_axis"))
        return jitted(params, tasks, keys)

    run.lower = jitted.lower
    run.jitted = jitted
    return run


# ----------------------------------------------------------------------------------------------------
# bad input, refused on the host before anything is compiled


def _concrete(tree) -> bool:
    """True when no leaf of ``tree`` is a tracer (the caller runs outside jit / vmap)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def _check_key(key, raw_shape, what: str, hint: str = "") -> None:
    """Typed keys pass; raw uint32 keys must have ``raw_shape`` (shapes only: valid under jit)."""
    if not jax.dtypes.issubdtype(jnp.result_type(key), jax.dtypes.prng_key) and jnp.shape(key) != raw_shape:
        raise ValueError(f"{what}, got shape {jnp.shape(key)}{hint}")


def _check_params(policy: Policy, params) -> None:
    if policy.check_params is not None:
        policy.check_params(params)


def check_static(env_config, policy: Policy, filters=(), filter_params=(), accumulators=()) -> None:
    """The static half of a rollout's checks (valid under jit): the env config type, the policy's
    ``episode_steps`` and ``on_target`` against the env's, filter params and accumulators."""
    if not isinstance(env_config, env.EnvConfig):
        raise ValueError(f"env_config must be an env.EnvConfig, got {type(env_config).__name__}")
    if not isinstance(policy, Policy):
        raise ValueError(f"policy must be a steam_jax Policy, got {type(policy).__name__}")
    if policy.episode_steps is not None and policy.episode_steps != env_config.max_episode_steps:
        raise ValueError(
            f"policy {policy.name!r} is built for episodes of {policy.episode_steps} steps, but the env runs "
            f"max_episode_steps={env_config.max_episode_steps}; build it for this env (a STEAM wrap: "
            f"SteamConfig(episode_steps={env_config.max_episode_steps}), as evaluation.build_arm does)")
    if policy.on_target is not None and policy.on_target != env_config.on_target:
        raise ValueError(
            f"policy {policy.name!r} is built for on_target={policy.on_target!r}, but the env runs "
            f"on_target={env_config.on_target!r}; build it for this env (a STEAM wrap: "
            f"SteamConfig(on_target={env_config.on_target!r}), as evaluation.build_arm does)")
    if len(filter_params) != len(filters):
        raise ValueError(f"got {len(filters)} filters and {len(filter_params)} filter params; they must match")
    for a in accumulators:
        if not isinstance(a, metrics.Accumulator):
            raise ValueError(f"accumulators must be metrics.Accumulator objects, got {type(a).__name__}")


def check_batch(tasks: Task, keys, episode_params=None) -> int:
    """B, the batch size every leaf of ``tasks``, ``keys`` (and per-episode params) leads with;
    ValueError naming the sizes if they differ (shapes only, so it also runs under jit)."""
    if not isinstance(tasks, Task):
        raise ValueError(f"tasks must be a batched types.Task, got {type(tasks).__name__}")
    sizes = {}
    for name in ("obstacles", "starts", "goals", "map_shape"):
        shape = jnp.shape(getattr(tasks, name))
        if len(shape) < 1:
            raise ValueError(f"tasks.{name} has no batch axis (shape {shape}); stack episodes with tasks.batch_tasks "
                             "or call rollout for one episode")
        sizes[f"tasks.{name}"] = shape[0]
    kshape = jnp.shape(keys)
    if len(kshape) < 1:
        raise ValueError(f"keys must have a leading batch axis B (e.g. jax.random.split(key, B)), got shape {kshape}")
    _check_key(keys, kshape[:1] + (2,), "keys must be (B, 2) raw PRNG keys (e.g. jax.random.split(key, B))")
    sizes["keys"] = kshape[0]
    if episode_params is not None:
        for path, leaf in jax.tree_util.tree_flatten_with_path(episode_params)[0]:
            shape = jnp.shape(leaf)
            sizes[f"params{jax.tree_util.keystr(path)}"] = shape[0] if shape else None
    if len(set(sizes.values())) > 1:
        raise ValueError("the batch sizes differ: " + ", ".join(f"{k} {v}" for k, v in sizes.items())
                         + "; every task field, the keys and per-episode params need the same leading axis B")
    return sizes["keys"]


def batch_rollout_checks(env_config, policy: Policy, params, tasks: Task, keys, *, params_axis=None) -> None:
    """Everything ``batch_rollout`` checks, on the host: batch sizes, every episode's task
    (``env.check_task``), the policy's ``episode_steps`` and params (``policy.check_params``)."""
    if params_axis not in (None, 0):
        raise ValueError(f"params_axis must be None (shared params) or 0 (per episode), got {params_axis!r}")
    check_static(env_config, policy)
    b_size = check_batch(tasks, keys, params if params_axis == 0 else None)
    if _concrete(tasks):
        host = jax.tree_util.tree_map(np.asarray, tasks)
        for b in range(b_size):
            try:
                env.check_task(env_config, jax.tree_util.tree_map(lambda x: x[b], host))
            except ValueError as e:
                raise ValueError(f"episode {b} of the batch: {e}") from None
    if _concrete(params):
        _check_params(policy, params)
