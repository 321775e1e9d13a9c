"""Action filters: post-processors that run after action selection, and their composition.

A policy returns logits (N, 5); the runner picks actions with ``select_actions(logits, key, mode)``
and then passes them through a tuple of :class:`ActionFilter` before ``env.step``::

    fstates = init_filters(filters, obs, fparams, key)                      # once per episode
    actions, fstates = apply_filters(filters, fparams, fstates, obs, logits, actions, key)

A filter sees the observation, the logits (so a shield can use the whole distribution, not just the
chosen action) and the actions chosen so far (by selection and by earlier filters). Filters run left
to right; ``filters == ()`` returns the actions untouched (bit for bit). Recommended order:
``(stall_escape, cs_pibt)``: the stall escape proposes a random move and the shield, whose default
ordering puts the incoming action first, makes it collision-free. A stall escape placed *after* the
shield can reintroduce conflicts (POGEMA then resolves them).

:func:`filtered_policy` packs a policy and filters into a single ``Policy`` whose logits are a one-hot
(0 / -1e9) of the filtered action, for runners without a filter hook.

Filters by name (``--shield NAME``, eval configs' ``shield:``, ``make_filters``): ``register_filter``
adds a user's own, as ``policies.registry.register`` does for policies::

    register_filter("my-shield", lambda *, collision_system, strength=1.0: make_my_shield(strength))
    make_filters("my-shield", collision_system="soft")

A builder receives ``collision_system`` (the env's) if it names it, plus the caller's options.
Installed packages can register through the ``steam_jax.filters`` entry-point group.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp

from steam_jax._registry import Registry, call_builder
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


def init_filters(filters: Sequence[ActionFilter], obs: Observation, fparams: Sequence[Any] | None = None,
                 key: PRNGKey | None = None) -> tuple:
    """Initial states of all filters, as a tuple: ``filters[k].init(fparams[k], obs, fold_in(key, k))``.

    ``fparams`` None: the filters' defaults. ``key`` None: each filter's init gets None (the built-in
    filters draw nothing at init)."""
    if fparams is None:
        fparams = filter_params(filters)
    return tuple(f.init(p, obs, None if key is None else jax.random.fold_in(key, k))
                 for k, (f, p) in enumerate(zip(filters, fparams)))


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
        k_filt = None if key is None else jax.random.fold_in(key, 1)
        return (policy.init(params["policy"], obs, key), init_filters(filters, obs, params["filters"], k_filt))

    def apply(params, state, obs, key):
        pstate, fstates = state
        k_pol, k_sel, k_filt = jax.random.split(key, 3)
        logits, pstate = policy.apply(params["policy"], pstate, obs, k_pol)
        actions = select_actions(logits, k_sel, mode, temperature)
        actions, fstates = apply_filters(filters, params["filters"], fstates, obs, logits, actions, k_filt)
        onehot = jax.nn.one_hot(actions, NUM_ACTIONS, dtype=bool)
        out = jnp.where(onehot, 0.0, _MASKED_LOGIT).astype(jnp.float32)
        return out, (pstate, fstates)

    def check_params(params):
        if policy.check_params is not None:
            policy.check_params(params["policy"])

    name = "+".join([policy.name] + [f.name for f in filters])
    fparams = filter_params(filters)
    return Policy(init=init, apply=apply, params={"policy": policy.params, "filters": fparams},
                  name=name, default_action_mode=mode, dtype=policy.dtype, inner=policy,
                  episode_steps=policy.episode_steps, on_target=policy.on_target, check_params=check_params,
                  episode_params=None if policy.episode_params is None else (
                      lambda task: {"policy": policy.episode_params(task), "filters": fparams}))


@dataclass(frozen=True)
class FilterEntry:
    """A registered action filter: ``builder(**context, **options) -> ActionFilter`` (see the module
    docstring) and a one-line description."""

    builder: Callable[..., ActionFilter]
    description: str = ""


_FILTERS: Registry[FilterEntry] = Registry("action filter", "steam_jax.filters")


def register_filter(name: str, builder: Callable[..., ActionFilter], *, description: str = "",
                    replace: bool = False) -> None:
    """Make ``builder`` available as filter ``name`` (``--shield name``, eval configs, ``make_filters``)."""
    if not callable(builder):
        raise ValueError(f"action filter {name!r}: builder must be callable, got {type(builder).__name__}")
    if name in ("none", "off"):
        raise ValueError(f"{name!r} means 'no shield' and cannot name a filter")
    _FILTERS.add(name, FilterEntry(builder, description), replace=replace)


def unregister_filter(name: str) -> None:
    """Remove filter ``name`` (ValueError if it is not registered)."""
    _FILTERS.remove(name)


def filter_names() -> tuple[str, ...]:
    """Registered filter names (``--shield`` choices besides 'none')."""
    return _FILTERS.names()


def make_filter(name: str, *, collision_system: str = "soft", **options) -> ActionFilter:
    """Build registered filter ``name`` for an env with ``collision_system``."""
    entry = _FILTERS.get(name)
    f = call_builder(entry.builder, {"collision_system": collision_system}, options, f"action filter {name!r}")
    if not isinstance(f, ActionFilter):
        raise ValueError(f"action filter {name!r}: its builder returned {type(f).__name__}, not an ActionFilter")
    return f


def make_filters(shield: str | None = None, stall_escape: int | None = None, collision_system: str = "soft",
                 **shield_kwargs) -> tuple[ActionFilter, ...]:
    """Filters for the CLI flags ``--shield NAME`` and ``--stall-escape K``.

    Returns ``()`` when both are off; otherwise ``(stall_escape, shield)`` in the recommended order.
    ``shield``: a registered filter name ('cs-pibt' built in; None / 'none' / 'off' for no shield).
    ``collision_system`` must be the env's (``EnvConfig.collision_system``).
    """
    out = []
    if stall_escape is not None and stall_escape > 0:
        out.append(make_stall_escape(int(stall_escape)))
    if shield not in (None, "none", "off"):
        try:
            _FILTERS.canonical(shield)
        except ValueError:
            raise ValueError(f"unknown shield {shield!r}; expected 'none' or one of {filter_names()}") from None
        out.append(make_filter(shield, collision_system=collision_system, **shield_kwargs))
    return tuple(out)


register_filter("cs-pibt", make_cs_pibt, description="CS-PIBT collision shield (Veerapaneni et al. 2024)")
_FILTERS.add_alias("cs_pibt", "cs-pibt")
