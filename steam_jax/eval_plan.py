"""The evaluation plan: what every entry point builds and ``evaluation.evaluate`` runs.

``steam-jax eval`` (flags), ``eval --config`` (``eval_config.load_plan``), ``sweep``, the paper
scripts and a ``jax.distributed`` job all describe a run as one frozen ``EvalPlan``: the env, the
episodes (``EpisodeSpec``: map, agent count, task seed) and a tuple of ``Arm`` s, each a registered
policy by name with its builder options, checkpoint and dtype, an optional STEAM config (and sweep
grid over its traced params), the action filters and the action selection. ``check_plan`` checks
the data; ``evaluation.prepare`` builds it and validates the rest (the builders, the policies
against the env, the tasks), all before anything is compiled. ``plan_record`` is the plan in JSON
form, resolved (default checkpoint by content, the policy's default action mode, the network's
dtype, every ``SteamConfig`` field): what a resumable run stores and compares field by field.

Nothing here imports a policy or pogema at import time.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

from steam_jax.env import EnvConfig
from steam_jax.policies import registry


@dataclass(frozen=True)
class EpisodeSpec:
    """One evaluation episode: a named map string, an agent count and a task seed."""

    map_name: str
    map_str: str
    num_agents: int
    seed: int


def make_specs(maps: dict[str, str], agents: Iterable[int], seeds: Iterable[int]) -> list[EpisodeSpec]:
    """Cartesian grid (pogema-toolbox ``grid_search`` order: maps x agents x seeds)."""
    agents, seeds = list(agents), list(seeds)
    if not maps:
        raise ValueError("no maps selected (check --maps / --map-names)")
    if not agents or any(int(a) < 1 for a in agents):
        raise ValueError(f"agent counts must be positive integers, got {agents}")
    return [EpisodeSpec(name, m, int(a), int(s)) for name, m in maps.items() for a in agents for s in seeds]


#: option values an arm may carry (they are stored in JSON and compared on resume)
_SCALARS = (str, int, float, bool, type(None))


def _frozen_items(value, what: str) -> tuple:
    """A mapping (or pairs) -> sorted ``((key, value), ...)``, lists made tuples, so the arm is hashable."""
    items = value.items() if isinstance(value, Mapping) else value
    out = []
    for k, v in items:
        if not isinstance(k, str) or not k:
            raise ValueError(f"{what}: keys must be non-empty strings, got {k!r}")
        out.append((k, tuple(v) if isinstance(v, list) else v))
    return tuple(sorted(out))


@dataclass(frozen=True)
class Arm:
    """One algorithm of a plan; every field but ``chunk_size`` fixes its results.

    Attributes:
      alias: the records' ``algorithm`` (a sweep adds each setting's label).
      policy: a registered policy name (``policies.registry``).
      options: the builder's own keywords (``make_policy(name, **options)``), as ``{key: value}``
        or sorted pairs; values are JSON scalars or lists of them.
      checkpoint, dtype: for policies with weights / a network (None: the default checkpoint,
        float32). ``dtype="auto"`` is resolved when the arm is made (``registry.resolve_dtype``), so
        the plan and its records hold the dtype that ran.
      steam: wrap the policy with STEAM (``SteamConfig``; the plan sets its ``episode_steps`` and
        ``on_target`` to the env's), or None.
      sweep: ``{SteamParams field: values}``, the grid ``sweep.make_param_grid`` runs in one
        compiled function (needs ``steam``).
      shield, stall_escape: the action filters (``evaluation.make_filters``).
      action_mode: 'argmax' | 'sample' | None (the policy's default); temperature: when sampling.
      seed: episode k's key is ``fold_in(PRNGKey(seed), k)``.
      chunk_size: episodes per jitted call (None: the plan's); changes no result.
    """

    alias: str
    policy: str = "greedy"
    options: tuple = ()
    checkpoint: str | None = None
    dtype: str | None = None
    steam: Any = None
    sweep: tuple = ()
    shield: str | None = None
    stall_escape: int = 0
    action_mode: str | None = None
    temperature: float = 1.0
    seed: int = 0
    chunk_size: int | None = field(default=None, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "options", _frozen_items(self.options, f"arm {self.alias!r} options"))
        object.__setattr__(self, "sweep", tuple((k, tuple(v) if isinstance(v, (list, tuple)) else (v,))
                                                for k, v in _frozen_items(self.sweep, f"arm {self.alias!r} sweep")))
        if self.shield in ("none", "off"):
            object.__setattr__(self, "shield", None)
        if self.dtype == registry.AUTO:
            object.__setattr__(self, "dtype", registry.resolve_dtype(self.policy, self.dtype))


@dataclass(frozen=True)
class EvalPlan:
    """A whole evaluation: ``env``, the episodes ``specs`` (every arm plays them all, episode k with
    the same task and key) and the ``arms``; ``chunk_size`` (episodes per jitted call for arms that
    name none) changes no result, so it is not compared."""

    env: EnvConfig
    specs: tuple
    arms: tuple
    chunk_size: int = field(default=64, compare=False)

    def __post_init__(self):
        from steam_jax.steam import SteamConfig

        object.__setattr__(self, "specs", tuple(self.specs))
        arms = tuple(self.arms)
        if isinstance(self.env, EnvConfig):  # a STEAM arm predicts for the env it runs in
            arms = tuple(dataclasses.replace(a, steam=arm_steam_config(a.steam, self.env.max_episode_steps, self.env.on_target))
                         if isinstance(a, Arm) and isinstance(a.steam, SteamConfig) else a for a in arms)
        object.__setattr__(self, "arms", arms)


def arm_steam_config(steam_cfg, max_episode_steps: int, on_target: str):
    """``steam_cfg`` set to the env it runs in: its ``episode_steps`` (which bounds horizon 'full') and
    its ``on_target`` rule."""
    if steam_cfg.full_horizon and steam_cfg.episode_steps != max_episode_steps:
        steam_cfg = dataclasses.replace(steam_cfg, episode_steps=max_episode_steps)
    if steam_cfg.on_target != on_target:  # the prediction removes arrivals as the env does
        steam_cfg = dataclasses.replace(steam_cfg, on_target=on_target)
    return steam_cfg


def _int(v, lo: int) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= lo


def check_plan(plan: EvalPlan) -> None:
    """ValueError naming the first problem of the plan's data (the builders, the policies against the
    env and the tasks are checked by ``evaluation.prepare``, which calls this first)."""
    from steam_jax.policies.base import ACTION_MODES
    from steam_jax.steam import SteamConfig

    if not isinstance(plan, EvalPlan):
        raise ValueError(f"expected an EvalPlan, got {type(plan).__name__}")
    if not isinstance(plan.env, EnvConfig):
        raise ValueError(f"plan.env must be an EnvConfig, got {type(plan.env).__name__}")
    if not plan.specs:
        raise ValueError("the plan has no episodes")
    maps: dict[str, str] = {}
    for s in plan.specs:
        if not isinstance(s, EpisodeSpec):
            raise ValueError(f"plan.specs must hold EpisodeSpecs, got {type(s).__name__}")
        if not _int(s.num_agents, 1) or isinstance(s.seed, bool) or not isinstance(s.seed, int):
            raise ValueError(f"episode ({s.map_name!r}, {s.num_agents!r} agents, seed {s.seed!r}): the agent count "
                             "must be an int >= 1 and the seed an int")
        if maps.setdefault(s.map_name, s.map_str) != s.map_str:
            raise ValueError(f"two different maps are named {s.map_name!r}; give every map its own name")
    if not _int(plan.chunk_size, 1):
        raise ValueError(f"chunk_size must be an integer >= 1, got {plan.chunk_size!r}")
    if not plan.arms:
        raise ValueError("the plan has no arms (algorithms)")
    seen = set()
    for a in plan.arms:
        if not isinstance(a, Arm):
            raise ValueError(f"plan.arms must hold Arms, got {type(a).__name__}")
        what = f"arm {a.alias!r}"
        if not isinstance(a.alias, str) or not a.alias:
            raise ValueError(f"every arm needs a non-empty alias, got {a.alias!r}")
        if a.alias in seen:
            raise ValueError(f"two arms are named {a.alias!r}; aliases name the result records and must differ")
        seen.add(a.alias)
        if not isinstance(a.policy, str):
            raise ValueError(f"{what}: policy must be a registered policy's name, got {type(a.policy).__name__}")
        for k, v in a.options:
            if k in ("checkpoint", "dtype", "max_episode_steps"):
                raise ValueError(f"{what}: option {k!r} is set by the arm's {k} field / the env, not as an option")
            if not (isinstance(v, _SCALARS) or isinstance(v, tuple) and all(isinstance(x, _SCALARS) for x in v)):
                raise ValueError(f"{what}: option {k}={v!r} is not a string, number, bool, null or a list of them")
        if a.steam is not None and not isinstance(a.steam, SteamConfig):
            raise ValueError(f"{what}: steam must be a SteamConfig or None, got {type(a.steam).__name__}")
        if a.sweep and a.steam is None:
            raise ValueError(f"{what}: a sweep grid is over STEAM's params; give the arm a steam config")
        if not _int(a.stall_escape, 0):
            raise ValueError(f"{what}: stall_escape must be an integer >= 0, got {a.stall_escape!r}")
        if a.action_mode is not None and a.action_mode not in ACTION_MODES:
            raise ValueError(f"{what}: action_mode must be 'argmax' or 'sample' (None: the policy's default), "
                             f"got {a.action_mode!r}")
        if isinstance(a.temperature, bool) or not isinstance(a.temperature, (int, float)) \
                or not math.isfinite(a.temperature) or a.temperature <= 0:
            raise ValueError(f"{what}: temperature must be a finite number > 0, got {a.temperature!r}")
        if isinstance(a.seed, bool) or not isinstance(a.seed, int):
            raise ValueError(f"{what}: seed must be an integer, got {a.seed!r}")
        if a.chunk_size is not None and not _int(a.chunk_size, 1):
            raise ValueError(f"{what}: chunk_size (episodes per jitted call) must be an integer >= 1, got {a.chunk_size!r}")


def episodes_record(specs) -> dict:
    """The episodes in JSON form: the maps (name, hash of the map text), agent counts and seeds in
    order of appearance, plus the episode list itself when it is not their grid (``make_specs``)."""
    from steam_jax.resumable import text_digest

    maps = {s.map_name: text_digest(s.map_str) for s in specs}
    agents = list(dict.fromkeys(s.num_agents for s in specs))
    seeds = list(dict.fromkeys(s.seed for s in specs))
    rec: dict[str, Any] = {"maps": [[k, v] for k, v in maps.items()], "agents": agents, "seeds": seeds}
    listed = [(s.map_name, s.num_agents, s.seed) for s in specs]
    if listed != [(m, n, seed) for m in maps for n in agents for seed in seeds]:
        rec["episodes"] = [list(e) for e in listed]
    return rec


def checkpoint_record(policy_name: str, checkpoint) -> dict | None:
    """The checkpoint an arm loads (its policy's default when none is given) by path and content, so a
    resumed run whose default changed, or whose file was replaced under the same name, is refused."""
    from steam_jax.policies.registry import default_checkpoint
    from steam_jax.resumable import file_digest

    checkpoint = default_checkpoint(policy_name) if checkpoint is None else checkpoint
    return None if checkpoint is None else {"path": str(checkpoint), "sha256": file_digest(checkpoint)}


def arm_record(arm: Arm, policy) -> dict:
    """What fixes an arm's results, JSON-able: every compared ``Arm`` field, resolved with the built
    ``policy`` (its action mode and dtype; None-dtype policies record none)."""
    from steam_jax import steam
    from steam_jax.resumable import jsonable

    rec = {f.name: jsonable(getattr(arm, f.name)) for f in dataclasses.fields(Arm) if f.compare}
    mode = policy.default_action_mode if arm.action_mode is None else arm.action_mode
    rec.update(
        options=dict(rec["options"]), sweep={k: list(v) for k, v in arm.sweep},
        checkpoint=checkpoint_record(arm.policy, arm.checkpoint),
        steam=None if arm.steam is None else steam.config_record(arm.steam),
        action_mode=mode, temperature=float(arm.temperature) if mode == "sample" else None,
    )
    del rec["dtype"]
    if policy.dtype is not None:  # the network's compute dtype: a bf16 run never resumes an f32 one
        rec["dtype"] = str(policy.dtype)
    return rec


def plan_record(plan: EvalPlan, policies) -> dict:
    """The plan in JSON form (``policies``: each arm's built policy, ``evaluation.prepare``): env,
    episodes (``episodes_record``) and ``arms`` (``arm_record``). Chunk sizes and devices are not in
    it: they change no result."""
    from steam_jax.resumable import jsonable

    return {"env": jsonable(plan.env), **episodes_record(plan.specs),
            "arms": [arm_record(a, p) for a, p in zip(plan.arms, policies)]}
