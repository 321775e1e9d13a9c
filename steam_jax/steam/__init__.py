"""STEAM: test-time spatial, temporal and emergent congestion corrections for any Policy.

Public API: ``SteamConfig``, ``SteamParams``, ``make_params``, ``wrap(policy, steam_config) -> Policy``,
``diagnostics(state)``, ``validate_params``. See docs/steam.md.
"""

from steam_jax.steam.config import SteamConfig, SteamParams, make_params, validate_config
from steam_jax.steam.wrapper import (
    SteamDiagnostics,
    SteamState,
    congestion_update,
    diagnostics,
    penalty_map,
    validate_params,
    wrap,
)

__all__ = [
    "SteamConfig",
    "SteamParams",
    "SteamDiagnostics",
    "SteamState",
    "congestion_update",
    "diagnostics",
    "make_params",
    "penalty_map",
    "validate_config",
    "validate_params",
    "wrap",
]
