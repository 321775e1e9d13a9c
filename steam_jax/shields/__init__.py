"""Action filters: the CS-PIBT collision shield and the stall escape (see docs/shields.md).

Both are :class:`ActionFilter` post-processors that run after action selection; compose them with
any policy (greedy, MAPF-GPT, STEAM-wrapped) via the runner's filter tuple, :func:`apply_filters`,
or :func:`filtered_policy`. Filters by name: :func:`register_filter`, :func:`make_filters`.
The protocol lives in ``shields/base.py`` (as ``policies/base.py`` for policies); the filters and
``wrappers`` import it, and no filter imports ``wrappers``.
"""

from steam_jax.shields.base import ActionFilter
from steam_jax.shields.cs_pibt import (
    COLLISION_SYSTEMS,
    ORDERINGS,
    PRIORITY_MODES,
    CSPIBTState,
    ShieldInfo,
    agent_priorities,
    check_probabilities,
    cs_pibt_step,
    make_cs_pibt,
)
from steam_jax.shields.stall import StallState, make_stall_escape
from steam_jax.shields.wrappers import (
    FilterEntry,
    apply_filters,
    filter_names,
    filter_params,
    filtered_policy,
    init_filters,
    make_filter,
    make_filters,
    register_filter,
    unregister_filter,
)

__all__ = [
    "COLLISION_SYSTEMS",
    "ORDERINGS",
    "PRIORITY_MODES",
    "ActionFilter",
    "CSPIBTState",
    "FilterEntry",
    "ShieldInfo",
    "StallState",
    "agent_priorities",
    "apply_filters",
    "check_probabilities",
    "cs_pibt_step",
    "filter_names",
    "filter_params",
    "filtered_policy",
    "init_filters",
    "make_cs_pibt",
    "make_filter",
    "make_filters",
    "make_stall_escape",
    "register_filter",
    "unregister_filter",
]
