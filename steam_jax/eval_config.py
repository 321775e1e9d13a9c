"""Evaluation configs in the pogema-toolbox YAML style, validated before any compute; a config is one
``eval_plan.EvalPlan`` (``load_plan``), the same object the ``eval`` flags build for the same settings.

A config has an ``environment`` block (scalars or ``{grid_search: [...]}`` for ``num_agents``,
``map_name`` and ``seed``), an ``algorithms`` block (alias -> settings) and an optional ``maps`` source.
The MAPF-GPT eval configs in pogema-toolbox format load unchanged (their toolbox-only keys such as
``parallel_backend`` are accepted and ignored); ``map_name`` entries are regular expressions over the
map names, as in the toolbox's MultiMapWrapper.

Example::

    maps: benchmark:mazes            # or a maps.yaml path, or {generator: random, size: 20, density: 0.2, count: 8}
                                     # generator keys: generator (random|maze), size | height+width, density
                                     # or density_range [lo, hi] (per map, from its seed), count, first_seed;
                                     # generator primal2-maze: size (PRIMAL2 world size), density or
                                     # density_range, wall_components, connected, count, first_seed
    environment:
      on_target: nothing
      collision_system: soft
      max_episode_steps: 128
      seed: 0
      num_agents: {grid_search: [32, 64]}
      map_name: {grid_search: [validation-mazes-seed-00[0-7]]}
    algorithms:
      greedy: {name: greedy}
      greedy-STEAM: {name: greedy, steam: {alpha: 0.3, gamma_time: 4, gamma_dist: 4, update_interval: 5}}
      greedy-tuned: {name: greedy, steam: tuned.json}    # a file 'steam-jax tune' wrote (every SteamConfig field)
      gpt-shield: {name: mapf-gpt, checkpoint: checkpoints/x.msgpack, shield: cs-pibt, stall_escape: 3}
      gpt-argmax: {name: mapf-gpt, action_mode: argmax}   # default: the policy's own (mapf-gpt samples)
      gpt-small-chunks: {name: mapf-gpt, chunk_size: 8}   # episodes per jitted call (default --chunk-size)
      mine: {name: my-policy, options: {courtesy: 2.0}}  # a registered policy, with its builder's keywords
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from steam_jax.env import EnvConfig
from steam_jax.eval_plan import Arm, EvalPlan, make_specs
from steam_jax.policies import registry

ENV_KEYS = {"on_target", "collision_system", "max_episode_steps", "obs_radius", "seed", "num_agents", "map_name"}
ENV_IGNORED = {"name", "with_animation", "observation_type"}  # toolbox-only; observation is always MAPF
ALGO_KEYS = {"name", "checkpoint", "path_to_weights", "steam", "shield", "stall_escape", "action_mode", "temperature", "seed", "chunk_size",
             "dtype", "options"}
ALGO_IGNORED = {"parallel_backend", "num_process", "device"}
STEAM_KEYS = {"alpha", "gamma_time", "gamma_dist", "update_interval", "spatial", "temporal", "emergent",
              "reroute_check", "conflict_cost"}
TOP_KEYS = {"environment", "algorithms", "maps", "results_views"}


@dataclass(frozen=True)
class EvalConfig:
    env: dict
    maps_source: Any
    num_agents: tuple[int, ...]
    seeds: tuple[int, ...]
    map_patterns: tuple[str, ...]
    algorithms: tuple[Arm, ...] = field(default_factory=tuple)


def _grid(block: dict, key: str, kind: type, default):
    v = block.get(key, default)
    if isinstance(v, dict):
        if set(v) != {"grid_search"}:
            raise ValueError(f"environment.{key}: a dict value must be {{grid_search: [...]}}, got keys {sorted(v)}")
        v = v["grid_search"]
        if not isinstance(v, list) or not v:
            raise ValueError(f"environment.{key}.grid_search must be a non-empty list")
    vals = v if isinstance(v, list) else [v]
    for x in vals:
        if kind is int and (isinstance(x, bool) or not isinstance(x, int)):
            raise ValueError(f"environment.{key}: expected integers, got {x!r} ({type(x).__name__})")
        if kind is str and not isinstance(x, str):
            raise ValueError(f"environment.{key}: expected strings (map names / regexes), got {x!r}")
    return tuple(vals)


def parse_config(data: dict, base_dir: str | Path = ".") -> EvalConfig:
    """Validate a loaded YAML dict; raises ValueError naming the offending key."""
    if not isinstance(data, dict):
        raise ValueError("an eval config must be a mapping with 'environment' and 'algorithms'")
    unknown = set(data) - TOP_KEYS
    if unknown:
        raise ValueError(f"unknown top-level config key(s): {sorted(unknown)}; allowed: {sorted(TOP_KEYS)}")
    envb = data.get("environment") or {}
    unknown = set(envb) - ENV_KEYS - ENV_IGNORED
    if unknown:
        raise ValueError(f"unknown environment key(s): {sorted(unknown)}; allowed: {sorted(ENV_KEYS | ENV_IGNORED)}")
    if envb.get("observation_type", "MAPF") not in ("MAPF", "POMAPF", "default"):
        raise ValueError(f"environment.observation_type {envb['observation_type']!r} is not a pogema observation type")
    env = {
        "on_target": envb.get("on_target", "nothing"),
        "collision_system": envb.get("collision_system", "soft"),
        "max_episode_steps": envb.get("max_episode_steps", 128),
        "obs_radius": envb.get("obs_radius", 5),
    }
    for k in ("max_episode_steps", "obs_radius"):
        if isinstance(env[k], bool) or not isinstance(env[k], int):
            raise ValueError(f"environment.{k} must be an integer, got {env[k]!r}")
    num_agents = _grid(envb, "num_agents", int, 16)
    seeds = _grid(envb, "seed", int, 0)
    patterns = _grid(envb, "map_name", str, ".*")
    for p in patterns:
        try:
            re.compile(p)
        except re.error as e:
            raise ValueError(f"environment.map_name {p!r} is not a valid regular expression: {e}") from e

    maps_source = data.get("maps", "benchmark:mazes")
    if isinstance(maps_source, str) and not maps_source.startswith("benchmark:"):
        maps_source = str((Path(base_dir) / maps_source).resolve())

    algos = []
    for alias, a in (data.get("algorithms") or {}).items():
        if not isinstance(a, dict):
            raise ValueError(f"algorithms.{alias} must be a mapping")
        unknown = set(a) - ALGO_KEYS - ALGO_IGNORED
        if unknown:
            raise ValueError(f"unknown key(s) in algorithms.{alias}: {sorted(unknown)}; allowed: {sorted(ALGO_KEYS)}")
        name = a.get("name", alias)
        try:  # a registered policy (steam_jax.policies.registry), or an official spelling of one
            policy = registry.canonical_name(name)
        except ValueError:
            raise ValueError(f"algorithms.{alias}.name {name!r} is unknown; expected one of "
                             f"{sorted(registry.names())}") from None
        st = a.get("steam")
        if st is True:
            st = {}
        steam_file = None
        if isinstance(st, str):  # a file 'steam-jax tune' wrote (tune.load_steam_config), relative to the config
            steam_file, st = str((Path(base_dir) / st).resolve()), None
        if st not in (None, False):
            if not isinstance(st, dict):
                raise ValueError(f"algorithms.{alias}.steam must be true/false or a mapping")
            bad = set(st) - STEAM_KEYS
            if bad:
                raise ValueError(f"unknown STEAM key(s) in algorithms.{alias}.steam: {sorted(bad)}; allowed: {sorted(STEAM_KEYS)}")
        else:
            st = None
        mode = a.get("action_mode")
        if mode not in (None, "argmax", "sample"):
            raise ValueError(f"algorithms.{alias}.action_mode must be 'argmax' or 'sample' (omit it for the "
                             f"policy's default), got {mode!r}")
        chunk = a.get("chunk_size")
        if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
            raise ValueError(f"algorithms.{alias}.chunk_size (episodes per jitted call) must be an integer >= 1, "
                             f"got {chunk!r}")
        dtype = a.get("dtype")
        if dtype not in (None, "float32", "bfloat16", "auto"):
            raise ValueError(f"algorithms.{alias}.dtype must be 'float32', 'bfloat16' or 'auto' (the network's compute "
                             f"dtype), got {dtype!r}")
        if dtype is not None and not registry.get(policy).dtypes:
            raise ValueError(f"algorithms.{alias}.dtype: policy {policy!r} has no network, hence no compute "
                             f"dtype; drop the key (dtype applies to {[n for n in registry.names() if registry.get(n).dtypes]})")
        ckpt = a.get("checkpoint", a.get("path_to_weights"))
        if ckpt is not None:
            ckpt = str((Path(base_dir) / ckpt).resolve())
        options = a.get("options") or {}
        if not isinstance(options, dict):
            raise ValueError(f"algorithms.{alias}.options must be a mapping of the policy builder's keywords, "
                             f"got {options!r}")
        steam_cfg = None
        if st is not None:
            from steam_jax.steam import SteamConfig

            try:
                steam_cfg = SteamConfig(**st)
            except (TypeError, ValueError) as e:
                raise ValueError(f"algorithms.{alias}.steam: {e}") from None
        elif steam_file is not None:
            from steam_jax import tune

            try:  # its episode length and on_target rule are the env's, as for the flags
                steam_cfg = replace(tune.load_steam_config(steam_file), episode_steps=env["max_episode_steps"],
                                    on_target=env["on_target"])
            except ValueError as e:
                raise ValueError(f"algorithms.{alias}.steam: {e}") from None
        algos.append(
            Arm(
                alias=alias,
                policy=policy,
                options=options,
                checkpoint=ckpt,
                steam=steam_cfg,
                shield=a.get("shield"),
                stall_escape=int(a.get("stall_escape", 0)),
                action_mode=mode,
                temperature=float(a.get("temperature", 1.0)),
                seed=int(a.get("seed", 0)),
                chunk_size=chunk,
                dtype=dtype,
            )
        )
    if not algos:
        raise ValueError("the config lists no algorithms")
    return EvalConfig(env, maps_source, num_agents, seeds, patterns, tuple(algos))


def to_plan(cfg: EvalConfig, *, chunk_size: int = 64) -> EvalPlan:
    """The config's plan: its env, the maps it selects x agents x seeds (``make_specs``), its arms;
    ``chunk_size`` (``--chunk-size``) for arms without their own."""
    maps = select_maps(resolve_maps(cfg.maps_source), cfg.map_patterns)
    return EvalPlan(EnvConfig(**cfg.env), make_specs(maps, cfg.num_agents, cfg.seeds), cfg.algorithms,
                    chunk_size=chunk_size)


def load_plan(path: str | Path, *, chunk_size: int = 64) -> EvalPlan:
    """``to_plan`` of the config file at ``path``."""
    return to_plan(load_config(path), chunk_size=chunk_size)


def load_config(path: str | Path) -> EvalConfig:
    path = Path(path)
    if not path.exists():
        raise ValueError(f"config file not found: {path}")
    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except yaml.YAMLError as e:
        raise ValueError(f"config {path} is not valid YAML: {e}") from e
    return parse_config(data, base_dir=path.parent)


def resolve_maps(source) -> dict[str, str]:
    """Map source -> {name: map string}: 'benchmark:NAME', a maps.yaml / .map path, or a generator dict."""
    from steam_jax import maps

    if isinstance(source, str) and source.startswith("benchmark:"):
        return maps.benchmark_maps(source.split(":", 1)[1])
    if isinstance(source, str):
        p = Path(source)
        if not p.exists():
            raise ValueError(f"maps file not found: {p}")
        return {p.stem: maps.load_movingai_map(str(p))} if p.suffix == ".map" else maps.load_maps_yaml(str(p))
    if isinstance(source, dict):
        src = dict(source)
        gen = src.pop("generator", None)
        if gen == "primal2-maze":
            return _primal2_maze_maps(src)
        count = int(src.pop("count", 8))
        size = src.pop("size", 20)
        h, w = int(src.pop("height", size)), int(src.pop("width", size))
        density = float(src.pop("density", 0.3))
        drange = src.pop("density_range", None)
        first = int(src.pop("first_seed", 0))
        if src:
            raise ValueError(f"unknown generator key(s) in maps: {sorted(src)}")
        out = {}
        for s in range(first, first + count):
            if drange is not None:  # per-map density, deterministic in the map seed
                lo, hi = (float(x) for x in drange)
                density = round(lo + (hi - lo) * float(np.random.default_rng(s).random()), 3)
            if gen == "random":
                out[f"random-{h}x{w}-d{density}-seed-{s:03d}"] = maps.random_map(s, h, w, density)
            elif gen == "maze":
                out[f"maze-{h}x{w}-d{density}-seed-{s:03d}"] = maps.maze_map(s, h, w, density=density)
            else:
                raise ValueError(f"maps.generator must be 'random', 'maze' or 'primal2-maze', got {gen!r}")
        return out
    raise ValueError(f"cannot interpret maps source {source!r}")


def _primal2_maze_maps(src: dict) -> dict[str, str]:
    """``{generator: primal2-maze, size, density | density_range, wall_components, connected, count,
    first_seed}``: ``maps.primal2_maze_map(seed)`` for each map seed. A ``density_range`` is PRIMAL2's
    own d ~ U(lo, hi) draw from the map's RandomState (not the project's per-seed draw of the other
    generators); ``wall_components`` is an int or [min, max] (default PRIMAL2's training range 1..21)."""
    from steam_jax import maps

    src = dict(src)
    allowed = {"size", "density", "density_range", "wall_components", "connected", "count", "first_seed"}
    if set(src) - allowed:
        raise ValueError(f"unknown primal2-maze key(s) in maps: {sorted(set(src) - allowed)}; allowed: {sorted(allowed)}")
    if "density" in src and "density_range" in src:
        raise ValueError("primal2-maze: give density or density_range, not both")
    size = src.get("size", 40)
    size = tuple(size) if isinstance(size, list) else size  # [min, max]: w drawn per map
    tag = "-".join(str(x) for x in size) if isinstance(size, tuple) else str(size)
    density = src.get("density_range", src.get("density", (0.3, 0.8)))
    density = tuple(density) if isinstance(density, list) else density
    walls = src.get("wall_components", (1, 21))
    walls = tuple(walls) if isinstance(walls, list) else walls
    connected = src.get("connected", True)
    count, first = int(src.get("count", 8)), int(src.get("first_seed", 0))
    if count < 1:
        raise ValueError(f"primal2-maze count must be >= 1, got {count}")
    return {f"primal2-maze-{tag}-seed-{s:03d}": maps.primal2_maze_map(
        s, env_size=size, wall_components=walls, obstacle_density=density, connected=connected)
        for s in range(first, first + count)}


def select_maps(all_maps: dict[str, str], patterns) -> dict[str, str]:
    """Maps whose name fully matches any pattern, in config order; an unmatched pattern is an error."""
    out: dict[str, str] = {}
    for p in patterns:
        rx = re.compile(p)
        hit = [k for k in all_maps if rx.fullmatch(k)]
        if not hit:
            raise ValueError(f"map_name {p!r} matches no map in the selected map set")
        for k in hit:
            out.setdefault(k, all_maps[k])
    return out
