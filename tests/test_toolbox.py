"""pogema-toolbox interop: the same deterministic policy run inside toolbox evaluation() on real pogema
environments and through steam_jax's batched evaluation gives identical metrics."""

from __future__ import annotations

import pytest

pytest.importorskip("pogema_toolbox")

from steam_jax import evaluation, maps  # noqa: E402
from steam_jax.env import EnvConfig  # noqa: E402

MAP_NAMES = ["validation-mazes-seed-000", "validation-random-seed-002"]


@pytest.fixture(scope="module")
def toolbox_results():
    from pogema_toolbox.evaluator import evaluation as tb_evaluation

    from steam_jax import toolbox

    toolbox.register()
    cfg = {
        "environment": {
            "name": "Environment",
            "on_target": "nothing",
            "max_episode_steps": 24,
            "observation_type": "MAPF",
            "collision_system": "soft",
            "seed": 0,
            "num_agents": {"grid_search": [8]},
            "map_name": {"grid_search": MAP_NAMES},
        },
        "algorithms": {
            "greedy": {"name": "steam-jax", "policy": "greedy", "parallel_backend": "sequential"},
            "greedy-STEAM": {"name": "steam-jax", "policy": "greedy", "steam": True, "max_episode_steps": 24,
                             "parallel_backend": "sequential"},
        },
        "results_views": {},
    }
    return tb_evaluation(cfg)


@pytest.mark.parametrize("alias,steam_on", [("greedy", False), ("greedy-STEAM", True)])
def test_toolbox_and_steam_jax_give_identical_metrics(toolbox_results, alias, steam_on):
    env_config = EnvConfig("soft", "nothing", 24, 5)
    all_maps = {**maps.benchmark_maps("mazes"), **maps.benchmark_maps("random")}
    specs = evaluation.make_specs({k: all_maps[k] for k in MAP_NAMES}, [8], [0])
    steam_cfg = None
    if steam_on:
        from steam_jax.steam import SteamConfig

        steam_cfg = SteamConfig()
    plan = evaluation.EvalPlan(env_config, specs, (evaluation.Arm(alias, "greedy", steam=steam_cfg),), chunk_size=8)
    ours = evaluation.evaluate(plan, progress=False)
    theirs = [r for r in toolbox_results if r["algorithm"] == alias]
    key = lambda r: (r["env_grid_search"]["map_name"], r["env_grid_search"]["num_agents"])  # noqa: E731
    ours_by = {key(r): r["metrics"] for r in ours}
    assert len(theirs) == len(ours) == 2
    compared = 0
    for r in theirs:
        mine = ours_by[key(r)]
        for m in ("CSR", "ISR", "SoC", "makespan"):
            if m in r["metrics"]:
                assert mine[m] == pytest.approx(r["metrics"][m]), (key(r), m)
                compared += 1
    assert compared >= 2 * 3
