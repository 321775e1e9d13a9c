"""STEAM configuration: static sizes/switches (``SteamConfig``) and traced hyper-parameters (``SteamParams``).

``SteamConfig`` is frozen and hashable: it is closed over by the wrapped policy and decides shapes and
which code is traced. ``SteamParams`` is a pytree of float32 scalars living in the wrapped policy's
``params['steam']``, so a sweep can ``jax.vmap`` over alpha / gamma / Lambda / phi scale.
Validation happens on the host (``ValueError`` naming the problem) before anything is jitted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
from flax import struct

from steam_jax._checks import check_at_least
from steam_jax.env import ON_TARGET_MODES

#: ``'auto'`` buffer sizes (``SteamConfig.sizes``)
AUTO_POINTS_PER_AGENT = 16
AUTO_PAIR_GROUP = 16
#: fixed buffer sizes (SteamConfig's defaults were these before 'auto'): the speed benchmarks' work
#: and the setting of the studies recorded with them. ``SteamConfig(**FIXED_BUFFERS)``.
FIXED_BUFFERS = dict(max_points=128, pair_group=4, max_rerouted=64, max_delayed=16)

_TEMPORAL_POINTS = ("residual", "all")
_PHI = ("square", "linear")
_PARKED = ("include", "exclude")
_FIELD_FORMS = ("enter", "exit")


@dataclass(frozen=True)
class SteamConfig:
    """Static STEAM configuration (see docs/steam.md for every decision).

    Traced defaults (copied into ``SteamParams`` by ``wrap``; override per call via params):
      alpha: emergent strength (paper: 0.3).
      gamma_time, gamma_dist: temporal coefficients (paper: 4, 4).
      penalty: Lambda, the probe penalty added to the congested vertex (large: any detour counts).
      phi_scale: phi(D) = phi_scale * D**2 (or * D with ``phi='linear'``).
      tie_margin: constant added to every spatial penalty (0 = paper). A positive value makes an
        equal-cost alternative (D = 0, phi = 0) actually win the tie-break.
      eps: the paper's epsilon in lambda = gamma_time/(h+eps) + gamma_dist/(J(p,v)+eps).
      conflict_cost: with ``reroute_check``, what one predicted congestion point is taken to cost
        in steps (the wait it would take to resolve). Default 16, tuned on generated mazes
        (docs/steam.md, "The defaults").

    Static:
      update_interval: congestion-aware update every this many env steps (paper: 5).
      spatial, temporal, emergent: module switches (all False == the bare policy, bit for bit).
      horizon: H, prediction horizon in steps (an int >= 1), or ``'full'`` (default): the paper's
        whole shortest path, i.e. ``min(episode_steps, H_map * W_map - 1)`` steps (no shortest path is
        longer than the map has cells, and nothing after the episode's last step can happen), with
        the points at offsets beyond the episode's remaining steps dropped at every update.
      episode_steps: the episode length ``horizon='full'`` is bounded by (the env's
        ``max_episode_steps``; ``evaluation.build_arm`` and the CLI set it; set it yourself when you
        wrap a policy by hand for longer episodes: past this step the points are no longer cut by
        the remaining steps and H stays ``min(episode_steps, H_map * W_map - 1)``). Unused for an
        int horizon.
      on_target: the env's ``on_target`` rule (``EnvConfig.on_target``; ``evaluation.build_arm`` and
        the CLI set it, and the runner refuses an env with another one). Under 'finish' an agent
        predicted to reach its goal at offset h occupies that cell at h and nothing after it, as
        POGEMA removes it on arrival; under 'nothing' and 'restart' it stays on its goal in the
        prediction (under 'restart' the next goal is not known to the agents). Goals change only
        under 'restart': in the other modes the wrapper holds them fixed (its move table and
        corrected fields are not checked against new goals). Unused without the spatial and
        temporal modules.
      max_points: K, congestion points kept per update, earliest first (by offset h, then vertex
        before swap conflicts, then agent ids); the rest are counted in ``diagnostics.overflow``.
        ``'auto'``: ``AUTO_POINTS_PER_AGENT * N`` (see ``sizes``).
      pair_group: agents that share a (cell, h) are paired by a sorted-window scan over this many
        agents; pairs beyond it (more than ``pair_group`` agents on one cell at one offset) are never
        formed and are counted in ``diagnostics.unpaired``. ``pair_group >= N`` forms every pair.
        ``'auto'``: ``min(N, AUTO_PAIR_GROUP)``.
      parked_agents: agents standing on their goal (active, under ``on_target='nothing'``).
        'include' (default, the paper: an agent at its goal "remains at the goal" in the prediction):
        they take part in points, so a mover predicted to pass through a parked agent is probed and
        re-routed if it can be, but the cover never chooses a parked agent (its delay would be zero
        for every action); the mover of such a residual point is delayed instead. 'exclude': parked
        agents take part in no point (as if inactive).
      corrected_field: which weighted cost-to-go the inner policy sees for a re-routed agent.
        'enter': ``J(u)`` = the weights of the cells entered after u (``cost2go``'s convention),
        so a penalised cell keeps its static value and looks like a shortcut from its neighbours.
        'exit' (default): ``J(u) + pen(u)``: the cell's own penalty is paid when it is left, so a
        penalised cell is uphill from every neighbour and descending the field avoids it (see docs/steam.md).
      window: emergent neighbourhood radius R: neighbours j with Chebyshev distance
        max(|dr|, |dc|) <= R (R = 5 is MAPF-GPT's / POGEMA's 11x11 observation window).
      detect_swaps: also predict edge-swap conflicts (P_i(h-1) = P_j(h) and P_i(h) = P_j(h-1)); each
        agent of such a point probes / waits for the vertex *it* would enter.
      temporal_points: 'residual' (paper: points no probe could re-route) or 'all' (every point).
      temporal_aging: between updates a delayed agent's offset h counts down (h - steps since the
        update) and the delay is dropped once it falls below 1; False keeps h fixed until the next update.
      max_delayed: static slot count for delayed agents (their distance-to-v field is stored); the most
        urgent cover members (smallest h, then lowest id) get one, the rest are counted in ``diagnostics.delayed_overflow``.
        ``'auto'``: N (no delay is ever dropped).
      max_rerouted: static number of agents whose weighted field is recomputed per update (earliest
        intervention first); the rest keep the static field and are counted in ``diagnostics.rerouted_dropped``.
        ``'auto'``: N (no re-route is ever dropped). Slots without an agent cost nothing.
      cover_exact_limit: after kernelisation, a residual conflict graph with at most this many
        vertices is solved exactly by enumeration (2**limit subsets); larger ones fall back to greedy
        max-degree (recorded in ``diagnostics.cover_exact``).
      phi: 'square' (paper) or 'linear'.
      reroute_check: keep a re-route only if it pays in the prediction: after the corrected fields,
        the paths are predicted again and agent i keeps its field iff ``conflict_cost * (points of
        i before - points of i after) > (its predicted arrival after - before)``, the steps its
        detour costs; the others get their static field back (counted in
        ``diagnostics.total_rejected``). True (default): STEAM never adds a detour that its own
        prediction says does not pay. False: the paper's rule, every re-route kept (``SteamConfig.paper()``).

    The defaults process every congestion point, re-route and delay (``'auto'`` buffers) and keep
    the re-routes that pay (``reroute_check``); ``SteamConfig.paper()`` is the paper's rule.
    """

    alpha: float = 0.3
    gamma_time: float = 4.0
    gamma_dist: float = 4.0
    penalty: float = 1e4
    phi_scale: float = 1.0
    tie_margin: float = 0.0
    eps: float = 1e-3
    conflict_cost: float = 16.0
    update_interval: int = 5
    spatial: bool = True
    temporal: bool = True
    emergent: bool = True
    horizon: int | str = "full"
    episode_steps: int = 128
    on_target: str = "nothing"
    max_points: int | str = "auto"
    pair_group: int | str = "auto"
    parked_agents: str = "include"
    corrected_field: str = "exit"
    window: int = 5
    detect_swaps: bool = False
    temporal_points: str = "residual"
    temporal_aging: bool = True
    max_delayed: int | str = "auto"
    max_rerouted: int | str = "auto"
    cover_exact_limit: int = 10
    phi: str = "square"
    reroute_check: bool = True

    def __post_init__(self):
        validate_config(self)

    @classmethod
    def paper(cls, **overrides) -> "SteamConfig":
        """The STEAM paper's rule (every re-route kept: ``reroute_check=False``), other fields at
        their defaults unless overridden."""
        return cls(**{"reroute_check": False, **overrides})

    @property
    def any_module(self) -> bool:
        return self.spatial or self.temporal or self.emergent

    @property
    def needs_update(self) -> bool:
        """Prediction / probing only matters for the spatial and temporal modules."""
        return self.spatial or self.temporal

    @property
    def probes(self) -> bool:
        """An update probes its points: to re-route them, or to keep only the unavoidable ones temporal."""
        return self.spatial or (self.temporal and self.temporal_points == "residual")

    @property
    def full_horizon(self) -> bool:
        return self.horizon == "full"

    def sizes(self, num_agents: int) -> tuple[int, int, int, int]:
        """The static buffer sizes ``(max_points, pair_group, max_rerouted, max_delayed)`` for N agents,
        with ``'auto'`` resolved: every re-route and delay (N each), ``min(N, AUTO_PAIR_GROUP)`` agents
        per (cell, offset) and ``AUTO_POINTS_PER_AGENT * N`` points. The auto sizes are chosen from the
        measured counts on the densest cells of the STEAM paper's Table I (experiments/RESULTS.md);
        what they still drop is counted in the diagnostics and in every evaluation record."""
        n = int(num_agents)
        k = AUTO_POINTS_PER_AGENT * n if self.max_points == "auto" else self.max_points
        g = min(n, AUTO_PAIR_GROUP) if self.pair_group == "auto" else self.pair_group
        r = n if self.max_rerouted == "auto" else self.max_rerouted
        d = n if self.max_delayed == "auto" else self.max_delayed
        return max(1, k), max(2, g), max(1, r), max(1, d)

    def resolved_horizon(self, map_shape) -> int:
        """The static number of predicted steps H on a map of ``map_shape`` (see ``horizon``)."""
        if self.full_horizon:
            h, w = map_shape
            return max(1, min(self.episode_steps, int(h) * int(w) - 1))
        return self.horizon


@struct.dataclass
class SteamParams:
    """Traced STEAM hyper-parameters (float32 scalars; vmap over any of them)."""

    alpha: jnp.ndarray
    gamma_time: jnp.ndarray
    gamma_dist: jnp.ndarray
    penalty: jnp.ndarray
    phi_scale: jnp.ndarray
    tie_margin: jnp.ndarray
    eps: jnp.ndarray
    conflict_cost: jnp.ndarray


def _check_nonneg(name, value):
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ValueError(f"SteamConfig.{name} must be a finite number, got {value!r}")
    if value < 0:
        raise ValueError(f"SteamConfig.{name} must be >= 0, got {value!r}")


def validate_config(cfg: SteamConfig) -> None:
    """Raise ``ValueError`` naming the first invalid field."""
    for name in ("alpha", "gamma_time", "gamma_dist", "phi_scale", "tie_margin", "conflict_cost"):
        _check_nonneg(name, getattr(cfg, name))
    for name in ("penalty", "eps"):
        _check_nonneg(name, getattr(cfg, name))
        if getattr(cfg, name) <= 0:
            raise ValueError(f"SteamConfig.{name} must be > 0, got {getattr(cfg, name)!r}")
    check_at_least(cfg, 1, ("update_interval", "episode_steps"), integer=True)
    # an int, or the one word the field also takes
    for name, low, word in (("horizon", 1, "full"), ("max_points", 1, "auto"), ("max_delayed", 1, "auto"),
                            ("max_rerouted", 1, "auto"), ("pair_group", 2, "auto")):
        if getattr(cfg, name) != word:
            if isinstance(getattr(cfg, name), str):
                raise ValueError(f"SteamConfig.{name} must be an int >= {low} or {word!r}, got {getattr(cfg, name)!r}")
            check_at_least(cfg, low, (name,), integer=True)
    check_at_least(cfg, 0, ("window", "cover_exact_limit"), integer=True)
    if cfg.cover_exact_limit > 16:
        raise ValueError(f"SteamConfig.cover_exact_limit must be <= 16 (2**limit subsets), got {cfg.cover_exact_limit}")
    for name in ("spatial", "temporal", "emergent", "detect_swaps", "temporal_aging", "reroute_check"):
        if not isinstance(getattr(cfg, name), bool):
            raise ValueError(f"SteamConfig.{name} must be a bool, got {getattr(cfg, name)!r}")
    if cfg.temporal_points not in _TEMPORAL_POINTS:
        raise ValueError(f"SteamConfig.temporal_points must be one of {_TEMPORAL_POINTS}, got {cfg.temporal_points!r}")
    if cfg.phi not in _PHI:
        raise ValueError(f"SteamConfig.phi must be one of {_PHI}, got {cfg.phi!r}")
    if cfg.parked_agents not in _PARKED:
        raise ValueError(f"SteamConfig.parked_agents must be one of {_PARKED}, got {cfg.parked_agents!r}")
    if cfg.on_target not in ON_TARGET_MODES:
        raise ValueError(f"SteamConfig.on_target must be one of {ON_TARGET_MODES} (the env's rule), got {cfg.on_target!r}")
    if cfg.corrected_field not in _FIELD_FORMS:
        raise ValueError(f"SteamConfig.corrected_field must be one of {_FIELD_FORMS}, got {cfg.corrected_field!r}")


def make_params(cfg: SteamConfig, **overrides) -> SteamParams:
    """``SteamParams`` from the config's defaults, with optional overrides (validated on the host)."""
    values = {
        "alpha": cfg.alpha,
        "gamma_time": cfg.gamma_time,
        "gamma_dist": cfg.gamma_dist,
        "penalty": cfg.penalty,
        "phi_scale": cfg.phi_scale,
        "tie_margin": cfg.tie_margin,
        "eps": cfg.eps,
        "conflict_cost": cfg.conflict_cost,
    }
    unknown = set(overrides) - set(values)
    if unknown:
        raise ValueError(f"unknown STEAM params {sorted(unknown)}; expected a subset of {sorted(values)}")
    values.update(overrides)
    # Re-use the config validator for the numeric checks (it names the offending field).
    from dataclasses import replace

    replace(cfg, **{k: float(v) for k, v in values.items()})
    return SteamParams(**{k: jnp.float32(v) for k, v in values.items()})


def config_record(cfg: SteamConfig, params: SteamParams | None = None) -> dict:
    """The whole STEAM setting in JSON form, as result files store it and resuming compares it:
    ``{"config": every SteamConfig field, "params": the traced SteamParams values}`` (``params``
    default: the config's own, ``make_params(cfg)``; one setting, i.e. scalar leaves)."""
    from dataclasses import fields

    import numpy as np

    params = make_params(cfg) if params is None else params
    return {"config": {f.name: getattr(cfg, f.name) for f in fields(cfg)},
            "params": {f.name: float(np.asarray(getattr(params, f.name))) for f in fields(params)}}
