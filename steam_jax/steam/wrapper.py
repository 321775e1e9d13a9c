"""``wrap(policy, SteamConfig) -> Policy``: STEAM as a policy-agnostic, jittable wrapper.

Per step (one episode; the runner vmaps)::

    if step >= next_update:                 # every `update_interval` steps (first call included)
        paths  = shortest-path rollouts on the static fields, H steps
        points = congestion points (<= K, earliest first)
        probes = one batched BFS: can each involved agent avoid the vertex?  (spatial / temporal split)
        spatial : w_i^t = 1 + max phi(D) at the chosen vertices -> corrected fields J^(w^t)
        temporal: min vertex cover of the residual pairs -> (v_i, h_i) + distance field to v_i
    logits = inner(obs with fields = corrected fields)
           + dl_time (delayed agents, h aged between updates)
           + dl_emergent (every step, from the corrected fields of window neighbours)

Between updates the corrected fields and the delays are kept (rebuilt from scratch at each update).
The update is guarded by ``ops.at_most_once``, so under ``vmap`` it costs nothing on the steps where
no episode updates (a ``lax.cond`` would become a select and run every step).
With every module off, ``apply`` is the inner policy's ``apply`` (bit-identical logits).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from steam_jax import cost2go, ops
from steam_jax.policies.base import Policy
from steam_jax.steam import spatial as sp_mod
from steam_jax.steam.config import SteamConfig, SteamParams, config_record, make_params
from steam_jax.steam.emergent import density_counts, emergent_correction
from steam_jax.steam.predict import CongestionPoints, arrival_offsets, congestion_points, predict_paths
from steam_jax.steam.temporal import select_delayed, temporal_correction
from steam_jax.types import Array, Observation


@struct.dataclass
class SteamDiagnostics:
    """What the last congestion-aware update did (plus running totals), for pictures and analysis.

    Attributes (N agents, K = max_points):
      num_updates: () int32 updates so far. update_step: () int32 env step of the last update.
      points: ``CongestionPoints`` of the last update (K buffer; ``points.num_found`` all points).
      overflow: () int32 formed points beyond K at the last update; total_overflow / total_points: running sums.
      unpaired: () int32 points never formed at the last update (more than ``pair_group`` agents on
        one cell at one offset); total_unpaired: running sum. ``sum(points.valid) + overflow +
        unpaired == points.num_found``.
      point_spatial: (K,) bool, point re-routed spatially (else residual / temporal).
      point_agent: (K,) int32 agent that got the intervention (-1 for none).
      point_detour: (K,) float32 its detour cost D (0 for none).
      rerouted: (N,) bool agents whose weights changed; rerouted_dropped: () int32 beyond the buffer.
      delayed: (N,) bool agents with a temporal delay; delay_cell (N, 2); delay_h (N,) int32 (at update).
      cover_size: () int32; cover_exact: () bool (False if the greedy fallback was used).
      delayed_overflow: () int32 cover members without a slot.
      total_rerouted, total_delayed: () int32 running sums of agents re-routed / delayed per update.
      total_spatial: () int32 running sum of the points a probe found avoidable (``point_spatial``;
        re-routed when the spatial module is on); total_detour: () float32 running sum of their
        detour costs D (``point_detour``).
      total_rejected: () int32 running sum of the re-routes ``reroute_check`` turned down.
      total_kept, total_rerouted_dropped, total_delayed_overflow: () int32 running sums of
        ``sum(points.valid)``, ``rerouted_dropped`` and ``delayed_overflow`` (what ``episode_counters``
        reports).
    """

    num_updates: Array
    update_step: Array
    points: CongestionPoints
    overflow: Array
    total_overflow: Array
    total_points: Array
    unpaired: Array
    total_unpaired: Array
    point_spatial: Array
    point_agent: Array
    point_detour: Array
    rerouted: Array
    rerouted_dropped: Array
    delayed: Array
    delay_cell: Array
    delay_h: Array
    cover_size: Array
    cover_exact: Array
    delayed_overflow: Array
    total_rerouted: Array
    total_delayed: Array
    total_spatial: Array
    total_detour: Array
    total_rejected: Array
    total_kept: Array
    total_rerouted_dropped: Array
    total_delayed_overflow: Array


@struct.dataclass
class SteamState:
    """Wrapped policy state: the inner policy's state plus STEAM's held corrections.

    Attributes:
      inner: the inner policy's state.
      next_update: () int32 env step of the next congestion-aware update.
      goals: (N, 2) goals at the last update (a changed goal drops that agent's corrections).
      fields: (N, H, W) corrected cost-to-go (``None`` when the spatial module is off).
      slot: (N,) int32 delay slot (-1 = not delayed); vfields: (S, H, W) distance to each slot's
        vertex; delay_h: (N,) offset at the update (``None`` when temporal is off).
      diag: ``SteamDiagnostics`` (``None`` when neither spatial nor temporal is on).
      moves: (N, H * W) uint8 ``cost2go.greedy_moves`` of the static fields, which the prediction
        walks, and planes: (N, B, H, ceil(W/32)) uint32 ``cost2go.distance_planes`` of them, which the
        probes cut level sets from: computed once per episode, since goals never change outside
        ``on_target='restart'`` (``None`` there, when neither spatial nor temporal is on, and planes
        when no probe runs).

    ``fields`` and ``vfields`` are held (``ops.held_leaves``): only an update changes them, and an
    update needs an active agent, so the batched runner keeps them without a per-step select.
    """

    #: change only in an update, which needs an active agent (``ops.held_leaves``)
    held_fields: ClassVar[tuple] = ("fields", "vfields")

    inner: Any
    next_update: Array
    goals: Array
    fields: Any
    slot: Any
    vfields: Any
    delay_h: Any
    diag: Any
    moves: Any = None
    planes: Any = None


def _num_slots(cfg: SteamConfig, n: int) -> int:
    k, _, _, d = cfg.sizes(n)
    return max(1, min(d, k, n))


def _empty_diag(cfg: SteamConfig, n: int) -> SteamDiagnostics:
    """The diagnostics before the first update: the fields below, and every other one (a () int32
    count of the last update or running sum) at 0."""
    k = cfg.sizes(n)[0]
    zi = jnp.int32(0)
    pts = CongestionPoints(
        agents=jnp.zeros((k, 2), jnp.int32),
        cells=jnp.zeros((k, 2, 2), jnp.int32),
        h=jnp.ones((k,), jnp.int32),
        swap=jnp.zeros((k,), bool),
        valid=jnp.zeros((k,), bool),
        num_found=zi,
        num_paired=zi,
    )
    start = dict(
        update_step=jnp.int32(-1),
        points=pts,
        point_spatial=jnp.zeros((k,), bool),
        point_agent=jnp.full((k,), -1, jnp.int32),
        point_detour=jnp.zeros((k,), jnp.float32),
        rerouted=jnp.zeros((n,), bool),
        delayed=jnp.zeros((n,), bool),
        delay_cell=jnp.zeros((n, 2), jnp.int32),
        delay_h=jnp.zeros((n,), jnp.int32),
        cover_exact=jnp.bool_(True),
        total_detour=jnp.float32(0.0),
    )
    return SteamDiagnostics(**{f.name: start.get(f.name, zi) for f in dataclasses.fields(SteamDiagnostics)})


def congestion_update(cfg: SteamConfig, sparams: SteamParams, obs: Observation, moves: Array | None = None,
                      planes: Array | None = None) -> dict:
    """One congestion-aware update from the current observation (pure; the wrapper's core).

    ``moves``, ``planes``: ``cost2go.greedy_moves(obs.fields, obs.obstacles)`` and
    ``cost2go.distance_planes(obs.fields)``, when the caller holds them (the wrapper computes them once
    per episode where goals never change); the same result either way.

    Returns a dict with ``points``, ``paths``, ``changed``/``detour`` (K, 2) probe results,
    ``point_spatial``, ``point_agent``, ``point_detour`` and, per enabled module, ``fields``,
    ``rerouted``, ``rerouted_dropped`` (spatial) and the ``select_delayed`` outputs (temporal),
    plus ``residual`` (K,) bool.
    """
    n = obs.positions.shape[0]
    hm, wm = obs.obstacles.shape
    k, group, max_rerouted, _ = cfg.sizes(n)
    horizon = cfg.resolved_horizon((hm, wm))
    paths = predict_paths(obs.fields, obs.obstacles, obs.positions, horizon, moves)
    # Parked: standing on the goal while still active (on_target='nothing'); see SteamConfig.parked_agents.
    parked = obs.active & jnp.all(obs.positions == obs.goals, axis=-1)
    in_points = obs.active & ~parked if cfg.parked_agents == "exclude" else obs.active
    # 'full': offsets past the episode's last step cannot happen (obs.step steps are done). An episode
    # that outlives episode_steps (a config that does not match the env) keeps the static bound H
    # instead of switching STEAM off.
    h_limit = None
    if cfg.full_horizon:
        left = (cfg.episode_steps - obs.step).astype(jnp.int32)
        h_limit = jnp.where(left >= 1, left, horizon)

    def points_of(paths):
        # 'finish': an agent predicted to arrive leaves the map at that offset, as in POGEMA
        until = arrival_offsets(paths, obs.goals) if cfg.on_target == "finish" else None
        return congestion_points(paths, in_points, wm, k, cfg.detect_swaps, group, h_limit, hm * wm, until)

    pts = points_of(paths)
    out = {"points": pts, "paths": paths, "parked": parked}

    if cfg.probes:
        changed, detour = sp_mod.probe(
            obs.obstacles,
            obs.fields,
            obs.positions,
            obs.goals,
            pts.agents.reshape(-1),
            pts.cells.reshape(-1, 2),
            jnp.repeat(pts.valid, 2),
            sparams.penalty,
            paths[pts.agents, pts.h[:, None] - 1].reshape(-1, 2),  # each probed vertex's predecessor
            planes,
        )
        changed, detour = changed.reshape(k, 2), detour.reshape(k, 2)
        spatial_pt, choice = sp_mod.choose_interventions(changed, detour)
        spatial_pt = spatial_pt & pts.valid
    else:
        changed = jnp.zeros((k, 2), bool)
        detour = jnp.zeros((k, 2), jnp.float32)
        spatial_pt = jnp.zeros((k,), bool)
        choice = jnp.zeros((k,), jnp.int32)
    rows = jnp.arange(k)
    chosen_agent = pts.agents[rows, choice]
    chosen_cell = pts.cells[rows, choice]
    chosen_d = detour[rows, choice]
    out.update(
        changed=changed,
        detour=detour,
        point_spatial=spatial_pt,
        point_agent=jnp.where(spatial_pt, chosen_agent, -1),
        point_detour=jnp.where(spatial_pt, chosen_d, 0.0),
    )

    if cfg.spatial:
        vals = sp_mod.phi(chosen_d, sparams.phi_scale, cfg.phi) + sparams.tie_margin
        pen = sp_mod.penalty_weights(n, (hm, wm), chosen_agent, chosen_cell, vals, spatial_pt)
        big = jnp.iinfo(jnp.int32).max
        # earliest point first (points are sorted by h). A zero penalty (D = 0 and no tie margin)
        # changes no weight: unit weights give the static field bit for bit, so such an agent is
        # not recomputed (nor counted as re-routed) unless another of its points has a penalty.
        weighs = spatial_pt & (vals > 0)
        priority = jnp.full((n,), big, jnp.int32).at[jnp.where(weighs, chosen_agent, n)].min(
            jnp.arange(k, dtype=jnp.int32), mode="drop"
        )
        fields, rerouted, dropped = sp_mod.corrected_fields(
            obs.obstacles, obs.goals, obs.fields, pen, priority, min(n, k, max_rerouted), cfg.corrected_field
        )
        rejected = jnp.zeros((n,), bool)
        if cfg.reroute_check:
            fields, rerouted, rejected = _check_reroutes(sparams, obs, paths, pts, fields, rerouted, points_of)
        out.update(fields=fields, penalties=pen, rerouted=rerouted, rerouted_dropped=dropped, rejected=rejected)

    if cfg.temporal:
        residual = pts.valid & ~spatial_pt if cfg.temporal_points == "residual" else pts.valid
        sel = select_delayed(
            obs.obstacles, pts.agents, pts.h, residual, paths, n, _num_slots(cfg, n), cfg.cover_exact_limit,
            min(horizon + cfg.update_interval + 1, hm * wm),
            parked if cfg.parked_agents == "include" else None,
        )
        out.update(residual=residual, **sel)
    return out


def _points_per_agent(pts: CongestionPoints, n: int) -> Array:
    """(N,) int32: the kept points each agent takes part in."""
    rows = jnp.where(pts.valid[:, None], pts.agents, n)
    return jnp.zeros((n,), jnp.int32).at[rows.reshape(-1)].add(1, mode="drop")


def _check_reroutes(sparams, obs, paths, pts, fields, rerouted, points_of):
    """``SteamConfig.reroute_check``: predict again with the corrected fields (``points_of``: the
    update's own paths -> points) and keep agent i's re-route iff ``conflict_cost * (its points
    before - after) > its predicted arrival after - before``. Returns (fields, kept (N,) bool,
    rejected (N,) bool)."""
    n = obs.positions.shape[0]
    new_paths = predict_paths(fields, obs.obstacles, obs.positions, paths.shape[1] - 1)
    longer = arrival_offsets(new_paths, obs.goals) - arrival_offsets(paths, obs.goals)  # H when not there
    saved = (_points_per_agent(pts, n) - _points_per_agent(points_of(new_paths), n)).astype(jnp.float32)
    pays = sparams.conflict_cost * saved > longer.astype(jnp.float32)
    keep = rerouted & pays
    fields = jnp.where(keep[:, None, None], fields, obs.fields)  # not re-routed: already the static field
    return fields, keep, rerouted & ~pays


def _apply_update(cfg: SteamConfig, sparams: SteamParams, state: SteamState, obs: Observation) -> SteamState:
    u = congestion_update(cfg, sparams, obs, state.moves, state.planes)
    d = state.diag
    n = obs.positions.shape[0]
    pts = u["points"]
    rerouted = u.get("rerouted", jnp.zeros((n,), bool))
    delayed = (u["slot"] >= 0) if cfg.temporal else jnp.zeros((n,), bool)
    rerouted_dropped = u.get("rerouted_dropped", jnp.int32(0))
    delayed_overflow = u["overflow"] if cfg.temporal else jnp.int32(0)
    diag = d.replace(
        num_updates=d.num_updates + 1,
        update_step=obs.step.astype(jnp.int32),
        points=pts,
        overflow=pts.overflow,
        total_overflow=d.total_overflow + pts.overflow,
        total_points=d.total_points + pts.num_found,
        unpaired=pts.unpaired,
        total_unpaired=d.total_unpaired + pts.unpaired,
        point_spatial=u["point_spatial"],
        point_agent=u["point_agent"].astype(jnp.int32),
        point_detour=u["point_detour"].astype(jnp.float32),
        rerouted=rerouted,
        rerouted_dropped=rerouted_dropped,
        delayed=delayed,
        delay_cell=u["cell"] if cfg.temporal else d.delay_cell,
        delay_h=jnp.where(delayed, u["h"], 0) if cfg.temporal else d.delay_h,
        cover_size=jnp.sum(u["cover"], dtype=jnp.int32) if cfg.temporal else d.cover_size,
        cover_exact=u["cover_exact"] if cfg.temporal else d.cover_exact,
        delayed_overflow=u["overflow"] if cfg.temporal else d.delayed_overflow,
        total_rerouted=d.total_rerouted + jnp.sum(rerouted, dtype=jnp.int32),
        total_delayed=d.total_delayed + jnp.sum(delayed, dtype=jnp.int32),
        total_spatial=d.total_spatial + jnp.sum(u["point_spatial"], dtype=jnp.int32),
        total_detour=d.total_detour + jnp.sum(u["point_detour"].astype(jnp.float32)),
        total_rejected=d.total_rejected + jnp.sum(u.get("rejected", jnp.zeros((n,), bool)), dtype=jnp.int32),
        total_kept=d.total_kept + jnp.sum(pts.valid, dtype=jnp.int32),
        total_rerouted_dropped=d.total_rerouted_dropped + rerouted_dropped,
        total_delayed_overflow=d.total_delayed_overflow + delayed_overflow,
    )
    return state.replace(
        next_update=(obs.step + cfg.update_interval).astype(jnp.int32),
        goals=obs.goals,
        fields=u["fields"] if cfg.spatial else state.fields,
        slot=u["slot"] if cfg.temporal else state.slot,
        vfields=u["vfields"] if cfg.temporal else state.vfields,
        delay_h=u["h"] if cfg.temporal else state.delay_h,
        diag=diag,
    )


def wrap(policy: Policy, steam_config: SteamConfig | None = None) -> Policy:
    """Wrap any ``Policy`` with STEAM; the result follows the same protocol.

    ``params = {'inner': policy.params, 'steam': SteamParams}`` (all traced; vmap over e.g.
    ``params['steam'].alpha``). The static ``steam_config`` is closed over.
    """
    cfg = SteamConfig() if steam_config is None else steam_config
    if not isinstance(cfg, SteamConfig):
        raise ValueError(f"steam_config must be a SteamConfig, got {type(cfg).__name__}")
    if cfg.needs_update and policy.on_target not in (None, cfg.on_target):
        raise ValueError(f"policy {policy.name!r} is built for on_target={policy.on_target!r}, the STEAM config for "
                         f"{cfg.on_target!r}; give SteamConfig(on_target={policy.on_target!r})")
    inner = policy

    def init(params, obs, key):
        n = obs.positions.shape[0]
        hm, wm = obs.obstacles.shape
        s = _num_slots(cfg, n)
        inner_state = inner.init(params["inner"], obs, key)
        per_episode = cfg.needs_update and cfg.on_target != "restart"  # the static fields' tables
        return SteamState(
            inner=inner_state,
            next_update=jnp.asarray(obs.step, jnp.int32),
            goals=obs.goals,
            fields=obs.fields if cfg.spatial else None,
            slot=jnp.full((n,), -1, jnp.int32) if cfg.temporal else None,
            vfields=jnp.zeros((s, hm, wm), jnp.float32) if cfg.temporal else None,
            delay_h=jnp.zeros((n,), jnp.int32) if cfg.temporal else None,
            diag=_empty_diag(cfg, n) if cfg.needs_update else None,
            moves=cost2go.greedy_moves(obs.fields, obs.obstacles) if per_episode else None,
            planes=cost2go.distance_planes(obs.fields) if per_episode and cfg.probes else None,
        )

    def apply(params, state, obs, key):
        sparams = params["steam"]
        if not cfg.any_module:
            logits, inner_state = inner.apply(params["inner"], state.inner, obs, key)
            return logits, state.replace(inner=inner_state)

        if cfg.needs_update:
            # without an active agent there is nothing to correct: a finished episode of a batch
            # (the runner shows it no active agent) never triggers the update, so the held fields stay
            due = (obs.step >= state.next_update) & jnp.any(obs.active)

            # the per-episode tables go in as operands, not in the carry: a loop carries its own copy
            # of every carried leaf, and these never change
            def update(st, o, moves, planes):
                st = _apply_update(cfg, sparams, st.replace(moves=moves, planes=planes), o)
                return st.replace(moves=None, planes=None)

            state = ops.at_most_once(due, update, state.replace(moves=None, planes=None), obs, state.moves,
                                     state.planes, name="steam_update").replace(moves=state.moves, planes=state.planes)

        # Goals change only under 'restart' (the runner holds the env to cfg.on_target): elsewhere the
        # per-step select of whole (N, H, W) fields would copy the corrected fields for nothing.
        lifelong = cfg.on_target == "restart"
        same_goal = jnp.all(state.goals == obs.goals, axis=-1) if lifelong else jnp.ones(obs.active.shape, bool)
        fields = obs.fields
        if cfg.spatial:
            fields = jnp.where(same_goal[:, None, None], state.fields, obs.fields) if lifelong else state.fields
        inner_obs = obs.replace(fields=fields) if cfg.spatial else obs
        logits, inner_state = inner.apply(params["inner"], state.inner, inner_obs, key)

        if cfg.temporal:
            elapsed = obs.step - state.diag.update_step
            h_eff = state.delay_h - elapsed if cfg.temporal_aging else state.delay_h
            slot = jnp.where(same_goal & obs.active, state.slot, -1)
            logits = logits + temporal_correction(
                obs.obstacles, obs.positions, slot, h_eff, state.vfields,
                sparams.gamma_time, sparams.gamma_dist, sparams.eps,
            )
        if cfg.emergent:
            counts = density_counts(obs.obstacles, obs.positions, obs.active, fields, cfg.window)
            logits = logits + emergent_correction(logits, counts, sparams.alpha)
        return logits, state.replace(inner=inner_state)

    def check_params(params):
        validate_params(params["steam"])
        if inner.check_params is not None:
            inner.check_params(params["inner"])

    return Policy(
        init=init,
        apply=apply,
        params={"inner": policy.params, "steam": make_params(cfg)},
        name=f"{policy.name}+steam",
        default_action_mode=policy.default_action_mode,  # STEAM corrects logits; selection is the policy's
        dtype=policy.dtype,
        config=cfg,
        inner=policy,
        # horizon 'full' bounds its predictions by the episode it was configured for
        episode_steps=cfg.episode_steps if cfg.full_horizon and cfg.needs_update else policy.episode_steps,
        # the prediction removes arrivals under 'finish' only, so the env's rule must be the config's
        on_target=cfg.on_target if cfg.needs_update else policy.on_target,
        # a planner's per-episode params with the default STEAM params beside them
        episode_params=None if policy.episode_params is None else (
            lambda task: {"inner": policy.episode_params(task), "steam": make_params(cfg)}),
        check_params=check_params,
    )


def validate_params(sparams: SteamParams) -> None:
    """Host-side check of concrete (possibly batched) STEAM params; ``ValueError`` names the field."""
    for name in ("alpha", "gamma_time", "gamma_dist", "phi_scale", "tie_margin", "conflict_cost"):
        v = np.asarray(getattr(sparams, name))
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ValueError(f"STEAM param {name} must be finite and >= 0, got {v}")
    for name in ("penalty", "eps"):
        v = np.asarray(getattr(sparams, name))
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"STEAM param {name} must be finite and > 0, got {v}")


def diagnostics(state: SteamState) -> SteamDiagnostics | None:
    """The diagnostics of a wrapped policy state (``rollout(...).policy_state``)."""
    return state.diag


#: per-episode counters of an evaluation record (``episode_counters``), each summed over the updates:
#: what was dropped (the tables warn when any drop is non-zero; every STEAM record has these) ...
DROP_COUNTERS = ("steam_points_found", "steam_points_kept", "steam_reroutes_dropped", "steam_delays_dropped",
                 "steam_pairs_unformed")
#: ... then what STEAM did (records written before a counter existed lack it)
COUNTERS = (*DROP_COUNTERS, "steam_reroutes", "steam_delays", "steam_spatial_points", "steam_detour",
            "steam_reroutes_rejected")


def find_diagnostics(tree) -> SteamDiagnostics | None:
    """The ``SteamDiagnostics`` inside a policy state pytree, however the STEAM wrap is nested (plain,
    batched or swept: the leaves keep their leading axes); None when there is none (a policy without
    STEAM, or STEAM with only the emergent module, which predicts nothing). With several (STEAM
    wrapped twice) the outermost, first in pytree order."""
    found = [x for x in jax.tree_util.tree_leaves(tree, is_leaf=lambda x: isinstance(x, SteamDiagnostics))
             if isinstance(x, SteamDiagnostics)]
    return found[0] if found else None


def policy_record(policy: Policy, params, setting: int | None = None) -> dict | None:
    """``config_record`` of the STEAM wrap inside ``policy`` (itself or any ``inner`` policy) with the
    traced values found in ``params`` (its ``SteamParams``, however nested; ``setting``: the index
    into a sweep grid's leading axis). None for a policy without STEAM."""
    p = policy
    while p is not None and not isinstance(p.config, SteamConfig):
        p = p.inner
    if p is None:
        return None
    found = [x for x in jax.tree_util.tree_leaves(params, is_leaf=lambda x: isinstance(x, SteamParams))
             if isinstance(x, SteamParams)]
    sparams = found[0] if found else None
    if sparams is not None and setting is not None:
        sparams = jax.tree_util.tree_map(lambda x: np.asarray(x)[setting], sparams)
    return config_record(p.config, sparams)


def episode_counters(diag: SteamDiagnostics) -> dict[str, Array]:
    """``COUNTERS`` of the episode(s) ``diag`` describes, summed over their updates: points found
    (every pair), points kept (the K buffer's valid rows; ``found - kept - pairs_unformed`` points
    were dropped because the buffer was full), re-routes dropped (``max_rerouted``), delays dropped
    (cover members without one of the ``max_delayed`` slots) and pairs never formed (``pair_group``);
    then agents re-routed (fields recomputed, and kept) and delayed, points a probe found avoidable
    and the sum of their detour costs D (``steam_detour / steam_spatial_points`` is the mean detour),
    and re-routes that ``reroute_check`` turned down."""
    return {
        "steam_points_found": diag.total_points,
        "steam_points_kept": diag.total_kept,
        "steam_reroutes_dropped": diag.total_rerouted_dropped,
        "steam_delays_dropped": diag.total_delayed_overflow,
        "steam_pairs_unformed": diag.total_unpaired,
        "steam_reroutes": diag.total_rerouted,
        "steam_delays": diag.total_delayed,
        "steam_spatial_points": diag.total_spatial,
        "steam_detour": diag.total_detour,
        "steam_reroutes_rejected": diag.total_rejected,
    }


def penalty_map(diag: SteamDiagnostics, num_agents: int, shape) -> np.ndarray:
    """Host helper: (N, H, W) bool cells penalised for each agent at the last update."""
    out = np.zeros((num_agents,) + tuple(shape), bool)
    pts = jax.device_get(diag.points)
    agent = np.asarray(diag.point_agent)
    valid = np.asarray(diag.point_spatial)
    for k in np.nonzero(valid)[0]:
        r = 0 if pts.agents[k, 0] == agent[k] else 1
        out[agent[k], pts.cells[k, r, 0], pts.cells[k, r, 1]] = True
    return out
