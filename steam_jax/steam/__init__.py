"""STEAM: test-time spatial, temporal and emergent congestion corrections for any Policy.

Public API: ``SteamConfig`` (``SteamConfig.paper()``: the paper's rule; ``FIXED_BUFFERS``), ``SteamParams``,
``make_params``, ``wrap(policy, steam_config) -> Policy``,
``diagnostics(state)``, ``validate_params``; ``episode_counters`` (``COUNTERS``) and ``config_record`` /
``policy_record`` (the full setting), what evaluation records carry. See docs/steam.md.
"""

from steam_jax.steam.config import FIXED_BUFFERS, SteamConfig, SteamParams, config_record, make_params, validate_config
from steam_jax.steam.wrapper import (
    COUNTERS,
    SteamDiagnostics,
    SteamState,
    congestion_update,
    diagnostics,
    episode_counters,
    find_diagnostics,
    penalty_map,
    policy_record,
    validate_params,
    wrap,
)

__all__ = [
    "COUNTERS",
    "FIXED_BUFFERS",
    "SteamConfig",
    "SteamParams",
    "SteamDiagnostics",
    "SteamState",
    "config_record",
    "congestion_update",
    "diagnostics",
    "episode_counters",
    "find_diagnostics",
    "make_params",
    "penalty_map",
    "policy_record",
    "validate_config",
    "validate_params",
    "wrap",
]
