"""The policy protocol that MAPF-GPT, the greedy baseline and the STEAM wrapper all follow.

A policy is a pair of pure functions over ONE episode (vmap for batches), plus default params::

    state  = policy.init(params, obs, key)                      # PolicyState pytree
    logits, state = policy.apply(params, state, obs, key)       # logits (N, 5) float32

* ``obs`` is a ``steam_jax.types.Observation``: global obstacles, positions, goals, per-agent
  cost-to-go ``fields`` (N, H, W), ``active``, ``last_actions`` (actions *chosen* at the previous step,
  -1 before the first) and ``step``. Policies crop their own local windows from it; a policy must use
  ``obs.fields`` for cost-to-go (never recompute it), which is how STEAM's corrected maps reach it.
* ``logits`` are over POGEMA's actions 0 wait, 1 up, 2 down, 3 left, 4 right and must be finite.
  Action selection (argmax or sampling) is done by the caller with ``select_actions``.
* ``params`` are traced (so they can be vmapped, e.g. STEAM's alpha/gamma); anything that changes
  shapes lives in the Python closure that built the policy (static config).
* ``key`` is a ``jax.random`` key; deterministic policies ignore it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp

from steam_jax.env import ON_TARGET_MODES
from steam_jax.types import Array, Observation, Params, PolicyState, PRNGKey, Task

InitFn = Callable[[Params, Observation, PRNGKey], PolicyState]
ApplyFn = Callable[[Params, PolicyState, Observation, PRNGKey], tuple[Array, PolicyState]]


@dataclass(frozen=True)
class Policy:
    """A decentralised policy: ``init``/``apply`` pure functions, default ``params`` and what the host
    needs to know about it.

    Attributes:
      init: ``init(params, obs, key) -> state`` (a pytree), once per episode.
      apply: ``apply(params, state, obs, key) -> (logits (N, 5) float32, state)``, once per step.
      params: default params pytree (traced: a rollout compiled once serves any values).
      name: for reports.
      default_action_mode: how the policy acts when the caller names no mode ('argmax' or
        'sample'): MAPF-GPT samples (the official inference uses ``do_sample=True`` at temperature
        1); greedy, LaCAM replay and PRIMAL2 take the argmax. The runner, ``evaluation.evaluate``,
        ``viz.render_episode``, eval configs and the CLI use it unless an explicit ``action_mode`` is
        given; wrappers (STEAM, shields) keep the wrapped policy's default.
      dtype: the network's compute dtype ('float32' / 'bfloat16'); None for a policy without a
        network. Evaluation records it (``record["dtype"]``); wrappers keep it.
      config: the static configuration the policy was built from, for reports and checks (e.g. a
        ``MapfGptSettings`` for MAPF-GPT, a ``SteamConfig`` for a STEAM wrap); None if there is none.
      inner: the wrapped policy, for wrappers (STEAM, ``shields.filtered_policy``); else None.
      episode_steps: the episode length (``EnvConfig.max_episode_steps``) the policy is built for,
        None for any. The runner and ``evaluation.evaluate`` refuse an env with another length (a
        STEAM wrap with ``horizon='full'`` bounds its horizon by it).
      on_target: the env's ``on_target`` rule (``EnvConfig.on_target``) the policy is built for, None
        for any; refused like ``episode_steps`` (a STEAM wrap predicts arrivals by it).
      episode_params: ``episode_params(task) -> params`` computed on the host per episode, before
        the jitted rollout (a centralised planner's solution); the evaluation harness stacks them
        with the tasks (``runner.batch_rollout(..., params_axis=0)``). None: params are shared.
      check_params: ``check_params(params)`` raises ValueError naming an invalid value in concrete
        (possibly batched) params; called on the host where params enter (``runner``'s host entry
        points, ``evaluation.evaluate``, sweeps), never inside jit. None: no constraint.
    """

    init: InitFn
    apply: ApplyFn
    params: Any = None
    name: str = "policy"
    default_action_mode: str = "argmax"
    dtype: str | None = None
    config: Any = None
    inner: Policy | None = None
    episode_steps: int | None = None
    on_target: str | None = None
    episode_params: Callable[[Task], Params] | None = None
    check_params: Callable[[Params], None] | None = None

    def __post_init__(self):
        if self.default_action_mode not in ACTION_MODES:
            raise ValueError(f"Policy {self.name!r}: default_action_mode must be one of {ACTION_MODES}, "
                             f"got {self.default_action_mode!r}")
        if self.episode_steps is not None and (isinstance(self.episode_steps, bool) or not isinstance(
                self.episode_steps, int) or self.episode_steps < 1):
            raise ValueError(f"Policy {self.name!r}: episode_steps must be an int >= 1 or None, got {self.episode_steps!r}")
        if self.on_target is not None and self.on_target not in ON_TARGET_MODES:
            raise ValueError(f"Policy {self.name!r}: on_target must be one of {ON_TARGET_MODES} or None, got {self.on_target!r}")


#: the action selection modes of ``select_actions``
ACTION_MODES = ("argmax", "sample")


def resolve_action_mode(policy: "Policy", action_mode: str | None) -> str:
    """``action_mode`` if given, else the policy's ``default_action_mode``; ValueError if unknown."""
    mode = policy.default_action_mode if action_mode is None else action_mode
    if mode not in ACTION_MODES:
        raise ValueError(f"unknown action selection mode {mode!r}; expected 'argmax' or 'sample'")
    return mode


def stateless_init(params, obs, key):
    """``init`` for policies without state."""
    del params, obs, key
    return ()


def select_actions(logits: Array, key: PRNGKey, mode: str = "argmax", temperature: float = 1.0) -> Array:
    """Pick actions from logits (N, 5) -> (N,) int32.

    ``mode='argmax'``: ties go to the lowest action id (jnp.argmax semantics).
    ``mode='sample'``: sample from softmax(logits / temperature) with ``key``.
    """
    if mode == "argmax":
        return jnp.argmax(logits, axis=-1).astype(jnp.int32)
    if mode == "sample":
        return jax.random.categorical(key, logits / temperature, axis=-1).astype(jnp.int32)
    raise ValueError(f"unknown action selection mode {mode!r}; expected 'argmax' or 'sample'")
