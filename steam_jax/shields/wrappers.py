"""Action filters: post-processors that run after action selection, and their composition.

A policy returns logits (N, 5); the runner picks actions with ``select_actions(logits, key, mode)``
and then passes them through a tuple of :class:`ActionFilter` before ``env.step``::

    fstates = init_filters(filters, obs)                                    # once per episode
    actions, fstates = apply_filters(filters, fparams, fstates, obs, logits, actions, key)

A filter sees the observation, the logits (so a shield can use the whole distribution, not just the
chosen action) and the actions chosen so far (by selection and by earlier filters). Filters run left
to right; ``filters == ()`` returns the actions untouched (bit for bit). Recommended order:
``(stall_escape, cs_pibt)``: the stall escape proposes a random move and the shield, whose default
ordering puts the incoming action first, makes it collision-free. A stall escape placed *after* the
shield can reintroduce conflicts (POGEMA then resolves them).

:func:`filtered_policy` packs a policy and filters into a single ``Policy`` whose logits are a one-hot
(0 / -1e9) of the filtered action, for runners without a filter hook.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp

from steam_jax.policies.base import Policy, select_actions
from steam_jax.shields.base import ActionFilter, FilterApply, FilterInit  # noqa: F401  (re-exported)
from steam_jax.shields.cs_pibt import make_cs_pibt
from steam_jax.shields.stall import make_stall_escape
from steam_jax.types import NUM_ACTIONS, Array, Observation, PRNGKey

#: logit given to the actions a filtered policy did not choose (finite, so softmax stays defined).
_MASKED_LOGIT = -1e9


def filter_params(filters: Sequence[ActionFilter]) -> tuple:
    """The default params of each filter, as a tuple (the ``fparams`` of :func:`apply_filters`)."""
    return tuple(f.params for f in filters)


def init_filters(filters: Sequence[ActionFilter], obs: Observation) -> tuple:
    """Initial states of all filters, as a tuple."""
    return tuple(f.init(obs) for f in filters)


def apply_filters(
    filters: Sequence[ActionFilter],
    fparams: Sequence[Any] | None,
    fstates: Sequence[Any],
    obs: Observation,
    logits: Array,
    actions: Array,
    key: PRNGKey,
) -> tuple[Array, tuple]:
    """Run the filters left to right.

    Args:
      filters: tuple of ActionFilter (static). ``()`` returns ``actions`` unchanged.
      fparams: one params pytree per filter, or None for the filters' defaults.
      fstates: one state per filter (from :func:`init_filters`).
      obs: the Observation the policy saw.
      logits: (N, 5) the policy's logits.
      actions: (N,) int32 selected actions.
      key: jax.random key; filter k gets ``fold_in(key, k)``.
    Returns:
      (actions (N,) int32, new fstates tuple).
    """
    if fparams is None:
        fparams = filter_params(filters)
    if len(fparams) != len(filters) or len(fstates) != len(filters):
        raise ValueError(
            f"got {len(filters)} filters, {len(fparams)} params and {len(fstates)} states; they must match"
        )
    new_states = []
    for k, (f, p, s) in enumerate(zip(filters, fparams, fstates)):
        actions, s = f.apply(p, s, obs, logits, actions, jax.random.fold_in(key, k))
        new_states.append(s)
    return actions, tuple(new_states)


def filtered_policy(
    policy: Policy,
    filters: Sequence[ActionFilter],
    mode: str | None = None,
    temperature: float = 1.0,
) -> Policy:
    """A Policy that selects actions itself and passes them through ``filters``.

    Its logits are 0 for the filtered action and -1e9 elsewhere, so any caller's ``select_actions``
    (argmax or sampling) returns the filtered action. ``params = {'policy': ..., 'filters': (...)}``;
    state = (policy state, filter states). ``mode=None``: the wrapped policy's ``default_action_mode``.
    """
    filters = tuple(filters)
    if mode is None:
        mode = policy.default_action_mode
    if mode not in ("argmax", "sample"):
        raise ValueError(f"unknown action selection mode {mode!r}; expected 'argmax' or 'sample'")

    def init(params, obs, key):
        return (policy.init(params["policy"], obs, key), init_filters(filters, obs))

    def apply(params, state, obs, key):
        pstate, fstates = state
        k_pol, k_sel, k_filt = jax.random.split(key, 3)
        logits, pstate = policy.apply(params["policy"], pstate, obs, k_pol)
        actions = select_actions(logits, k_sel, mode, temperature)
        actions, fstates = apply_filters(filters, params["filters"], fstates, obs, logits, actions, k_filt)
        onehot = jax.nn.one_hot(actions, NUM_ACTIONS, dtype=bool)
        out = jnp.where(onehot, 0.0, _MASKED_LOGIT).astype(jnp.float32)
        return out, (pstate, fstates)

    name = "+".join([policy.name] + [f.name for f in filters])
    return Policy(init=init, apply=apply, params={"policy": policy.params, "filters": filter_params(filters)},
                  name=name, needs_fields=policy.needs_fields, default_action_mode=mode)


def make_filters(shield: str | None = None, stall_escape: int | None = None, collision_system: str = "soft",
                 **shield_kwargs) -> tuple[ActionFilter, ...]:
    """Filters for the CLI flags ``--shield {none,cs-pibt}`` and ``--stall-escape K``.

    Returns ``()`` when both are off; otherwise ``(stall_escape, cs_pibt)`` in the recommended order.
    ``collision_system`` must be the env's (``EnvConfig.collision_system``).
    """
    out = []
    if stall_escape is not None and stall_escape > 0:
        out.append(make_stall_escape(int(stall_escape)))
    if shield in (None, "none", "off"):
        pass
    elif shield in ("cs-pibt", "cs_pibt"):
        out.append(make_cs_pibt(collision_system=collision_system, **shield_kwargs))
    else:
        raise ValueError(f"unknown shield {shield!r}; expected 'none' or 'cs-pibt'")
    return tuple(out)
