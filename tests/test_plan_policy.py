"""--policy lacam: the expert's plan replayed through the jitted runner reaches every goal, with the
plan's own SoC / makespan (pogema metrics of a conflict-free plan)."""

from __future__ import annotations

import numpy as np

from steam_jax import evaluation, maps
from steam_jax.env import EnvConfig
from steam_jax.experts import plan_costs, solve
from steam_jax.policies.registry import make_policy


def test_lacam_plans_replay_to_success():
    cfg = EnvConfig("soft", "nothing", 64, 5)
    m = maps.benchmark_maps("random")
    specs = evaluation.make_specs({k: m[k] for k in list(m)[:2]}, [12], [0])
    pol = make_policy("lacam", max_episode_steps=cfg.max_episode_steps)
    res = evaluation.evaluate_policy(cfg, pol, pol.params, specs, algorithm="lacam", progress=False)
    assert pol.episode_params.failures == []
    for spec, r in zip(specs, res):
        task = evaluation.task_for_spec(spec, cfg)
        h, w = (int(x) for x in np.asarray(task.map_shape))
        sol = solve(np.asarray(task.obstacles)[:h, :w], np.asarray(task.starts), np.asarray(task.goals)[:, 0],
                    time_limit=60.0, seed=0, refine=True, refine_iters=200, portfolio=0)
        soc, makespan = plan_costs(sol.paths, np.asarray(task.goals)[:, 0])
        assert r["metrics"]["CSR"] == 1.0 and r["metrics"]["ISR"] == 1.0
        assert r["metrics"]["makespan"] == makespan
        assert r["metrics"]["SoC"] == soc  # pogema's s_i + 1 == the plan's arrival time
