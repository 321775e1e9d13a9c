"""steam_jax: test-time congestion-aware decentralized MAPF (STEAM) in JAX.

The public API (docs/DESIGN.md, "Public API"); every function handles ONE episode unless its name
says batch, and shapes are N agents, an H x W map, G goals per agent, B episodes, P settings::

    import jax, steam_jax as sj

    cfg = sj.EnvConfig(max_episode_steps=32)                               # static, hashable
    grids = [sj.random_map(seed, 12, 12, 0.2) for seed in range(4)]        # map strings
    tasks = sj.batch_tasks([sj.sample_task(jax.random.PRNGKey(i), g, 8) for i, g in enumerate(grids)])
    policy = sj.wrap(sj.make_policy("greedy"), sj.SteamConfig(episode_steps=32))
    run = sj.make_batch_rollout_fn(cfg, policy)                            # checks on the host, then jit
    out = run(policy.params, tasks, jax.random.split(jax.random.PRNGKey(0), 4))  # tasks: obstacles (B, H, W) ...
    out.metrics["CSR"]                                                      # (B,) float32

Names are imported on first use, so ``import steam_jax`` loads no JAX (nor torch / tensorflow /
numba, which only the converters and the expert need).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# name -> (module, attribute)
_EXPORTS = {
    # configuration
    "EnvConfig": ("steam_jax.env", "EnvConfig"),
    "SteamConfig": ("steam_jax.steam.config", "SteamConfig"),
    "SteamParams": ("steam_jax.steam.config", "SteamParams"),
    # shared pytrees
    "Task": ("steam_jax.types", "Task"),
    "EnvState": ("steam_jax.types", "EnvState"),
    "StepInfo": ("steam_jax.types", "StepInfo"),
    "Observation": ("steam_jax.types", "Observation"),
    # environment (pogema 1.4.0 semantics)
    "reset": ("steam_jax.env", "reset"),
    "step": ("steam_jax.env", "step"),
    "check_task": ("steam_jax.env", "check_task"),
    "check_actions": ("steam_jax.env", "check_actions"),
    "episode_metrics": ("steam_jax.metrics", "episode_metrics"),
    # maps and tasks (host side)
    "parse_map": ("steam_jax.maps", "parse_map"),
    "random_map": ("steam_jax.maps", "random_map"),
    "maze_map": ("steam_jax.maps", "maze_map"),
    "warehouse_map": ("steam_jax.maps", "warehouse_map"),
    "benchmark_maps": ("steam_jax.maps", "benchmark_maps"),
    "make_task": ("steam_jax.tasks", "make_task"),
    "sample_task": ("steam_jax.tasks", "sample_task"),
    "batch_tasks": ("steam_jax.tasks", "batch_tasks"),
    # policies
    "Policy": ("steam_jax.policies.base", "Policy"),
    "select_actions": ("steam_jax.policies.base", "select_actions"),
    "make_policy": ("steam_jax.policies.registry", "make_policy"),
    "register_policy": ("steam_jax.policies.registry", "register"),
    "policy_names": ("steam_jax.policies.registry", "names"),
    # STEAM
    "wrap": ("steam_jax.steam.wrapper", "wrap"),
    # action filters (shields)
    "ActionFilter": ("steam_jax.shields.base", "ActionFilter"),
    "make_cs_pibt": ("steam_jax.shields.cs_pibt", "make_cs_pibt"),
    "make_stall_escape": ("steam_jax.shields.stall", "make_stall_escape"),
    "make_filters": ("steam_jax.shields.wrappers", "make_filters"),
    "register_filter": ("steam_jax.shields.wrappers", "register_filter"),
    "filtered_policy": ("steam_jax.shields.wrappers", "filtered_policy"),
    # rollouts
    "rollout": ("steam_jax.runner", "rollout"),
    "batch_rollout": ("steam_jax.runner", "batch_rollout"),
    "sweep_rollout": ("steam_jax.runner", "sweep_rollout"),
    "make_batch_rollout_fn": ("steam_jax.runner", "make_batch_rollout_fn"),
    "RolloutOutput": ("steam_jax.runner", "RolloutOutput"),
    "Accumulator": ("steam_jax.metrics", "Accumulator"),
    # evaluation and sweeps (host harness)
    "EpisodeSpec": ("steam_jax.eval_plan", "EpisodeSpec"),
    "make_specs": ("steam_jax.eval_plan", "make_specs"),
    "task_for_spec": ("steam_jax.evaluation", "task_for_spec"),
    "EvalPlan": ("steam_jax.eval_plan", "EvalPlan"),
    "Arm": ("steam_jax.eval_plan", "Arm"),
    "prepare": ("steam_jax.evaluation", "prepare"),
    "evaluate": ("steam_jax.evaluation", "evaluate"),
    "evaluate_policy": ("steam_jax.evaluation", "evaluate_policy"),
    "summarize": ("steam_jax.evaluation", "summarize"),
    "format_table": ("steam_jax.evaluation", "format_table"),
    "make_param_grid": ("steam_jax.sweep", "make_param_grid"),
}

#: subpackages and modules reachable as attributes (``steam_jax.steam.diagnostics`` ...)
_SUBMODULES = ("cost2go", "env", "eval_plan", "evaluation", "maps", "metrics", "policies", "runner", "shields", "steam",
               "sweep", "tasks", "types")

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        module, attr = _EXPORTS[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value  # later lookups skip __getattr__
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f"steam_jax.{name}")
    raise AttributeError(f"module 'steam_jax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS) | set(_SUBMODULES))
