"""STEAM's per-episode counters in evaluation records, and the tables' warning when STEAM dropped work.

The counters (``steam.COUNTERS``) are sums over an episode's updates of what the diagnostics report
per update; a hand scene with one update gives their values directly, an evaluated cell is checked
against the per-update diagnostics traced step by step."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import cost2go, evaluation, maps, report, runner
from steam_jax.env import EnvConfig
from steam_jax.policies.greedy import make_greedy_policy
from steam_jax.steam import COUNTERS, FIXED_BUFFERS, SteamConfig, config_record, episode_counters, find_diagnostics, policy_record, wrap
from steam_jax.steam.config import make_params
from steam_jax.steam.wrapper import congestion_update
from steam_jax.types import Observation, Task


def _task(obstacles, starts, goals):
    return Task(obstacles=jnp.asarray(obstacles), starts=jnp.asarray(starts, jnp.int32),
                goals=jnp.asarray(goals, jnp.int32)[:, None], map_shape=jnp.asarray(np.shape(obstacles), jnp.int32))


def _one_update_counters(cfg, obstacles, starts, goals, steam_params=None):
    """Counters of a 3-step episode: one update (at step 0; the next would be at step 5). With a
    list of ``steam_params``, one (counters, diag) per entry, from one compiled rollout."""
    pol = wrap(make_greedy_policy(), cfg)
    fn = jax.jit(lambda p, t, k: runner.rollout(EnvConfig("soft", "nothing", 3), pol, p, t, k))
    out = []
    for sp in [pol.params["steam"]] if steam_params is None else steam_params:
        diag = find_diagnostics(fn({**pol.params, "steam": sp}, _task(obstacles, starts, goals),
                                   jax.random.PRNGKey(0)).policy_state)
        assert int(diag.num_updates) == 1
        out.append(({k: int(v) for k, v in episode_counters(diag).items()}, diag))
    return out[0] if steam_params is None else out


def test_counters_of_one_update_by_hand():
    # Open 5x5 grid, every goal the centre: agents 0-3 start next to it, 4 and 5 two cells away. At
    # h = 1 agents 0-3 share the centre (6 pairs), at h = 2 all six do (15): 21 points. A window of
    # pair_group = 4 forms 0+1+2+3+3+3 = 12 of the 15 at h = 2: 3 never formed, 18 formed, and a
    # K = 10 buffer keeps 10 of them (8 dropped). With one delay slot, all cover members but one lose
    # their delay (the cover of the K4 at h = 1 alone has 3 members).
    cfg = SteamConfig(spatial=False, emergent=False, horizon=2, max_points=10, pair_group=4, max_delayed=1)
    c, diag = _one_update_counters(cfg, np.zeros((5, 5), bool), [(1, 2), (3, 2), (2, 1), (2, 3), (0, 2), (2, 0)],
                                   [(2, 2)] * 6)
    assert int(diag.cover_size) >= 3
    assert c == {"steam_points_found": 21, "steam_points_kept": 10, "steam_reroutes_dropped": 0,
                 "steam_delays_dropped": int(diag.cover_size) - 1, "steam_pairs_unformed": 3,
                 "steam_reroutes": 0, "steam_delays": 1, "steam_spatial_points": 0, "steam_detour": 0,
                 "steam_reroutes_rejected": 0}
    rec = {"algorithm": "greedy+steam", "env_grid_search": {"num_agents": 6}, "metrics": c}
    (line,) = report.steam_warnings([rec])
    assert line.startswith("WARNING: STEAM dropped 8 of 21 congestion points")
    assert "3 pairs never formed" in line and f"{c['steam_delays_dropped']} delays (raise max_delayed)" in line
    assert "re-routes" not in line and "greedy+steam (1 episodes; at 6 agents)" in line

    # Two re-routable agents (tests/steam/test_steam_composition.py, TWIN) and a buffer for one field.
    # Agents 0 and 1 meet on (2, 2) at h = 2; 1 cannot avoid it (its goal is behind the one-cell
    # column (3, 2)), 0 can by row 0 in 8 moves instead of 4: D = 4. The same on the right: two
    # points, both spatial, detours 4 + 4.
    twin = np.array([[ch == "#" for ch in r] for r in ["...........", ".#.#...#.#.", "...........", "##.#####.##",
                                                       "##.#####.##"]])
    starts, goals = [(2, 0), (0, 2), (2, 10), (0, 8)], [(2, 4), (4, 2), (2, 6), (4, 8)]
    capped = SteamConfig(temporal=False, emergent=False, max_points=8, max_rerouted=1, episode_steps=3)
    c, _ = _one_update_counters(capped, twin, starts, goals)
    assert c["steam_reroutes_dropped"] == 1 and c["steam_points_found"] == c["steam_points_kept"] == 2
    assert (c["steam_reroutes"], c["steam_spatial_points"], c["steam_detour"], c["steam_delays"]) == (1, 2, 8, 0)
    (line,) = report.steam_warnings([{"algorithm": "a", "env_grid_search": {"num_agents": 4}, "metrics": c}])
    assert line.startswith("WARNING: STEAM dropped 1 re-routes (raise max_rerouted) in a")
    free = SteamConfig(temporal=False, emergent=False, max_points=8, episode_steps=3)
    c, diag = _one_update_counters(free, twin, starts, goals)
    assert c["steam_reroutes_dropped"] == 0 and c["steam_reroutes"] == 2 and c["steam_reroutes_rejected"] == 0
    # reroute_check (a horizon that sees the arrivals: 4 steps, 8 re-routed): each re-route saves its
    # one point and arrives 4 steps later, so it pays iff conflict_cost * 1 > 4; kept, the update is
    # the unchecked one
    seen = dataclasses.replace(free, horizon=12)
    c, diag = _one_update_counters(seen, twin, starts, goals)
    assert (c["steam_reroutes"], c["steam_spatial_points"], c["steam_detour"]) == (2, 2, 8)
    checked = dataclasses.replace(seen, reroute_check=True)
    costs = [make_params(dataclasses.replace(checked, conflict_cost=cost)) for cost in (4.0, 5.0)]  # traced
    for (cc, dd), kept in zip(_one_update_counters(checked, twin, starts, goals, costs), (0, 2)):
        assert (cc["steam_reroutes"], cc["steam_reroutes_rejected"]) == (kept, 2 - kept)
        assert np.asarray(dd.rerouted).sum() == kept
    assert cc == c
    # what the policy then sees: the static field for a turned-down re-route, the corrected one else
    obs = Observation(obstacles=jnp.asarray(twin), positions=jnp.asarray(starts, jnp.int32),
                      goals=jnp.asarray(goals, jnp.int32), fields=cost2go.distance_fields(jnp.asarray(twin), jnp.asarray(goals, jnp.int32)),
                      active=jnp.ones(4, bool), last_actions=jnp.full(4, -1, jnp.int32), step=jnp.int32(0))
    update = jax.jit(lambda sp: congestion_update(checked, sp, obs)["fields"])
    for sp, same in zip(costs, (True, False)):
        assert np.array_equal(np.asarray(update(sp)), np.asarray(obs.fields)) == same
    assert report.steam_warnings([{"algorithm": "a", "env_grid_search": {"num_agents": 4}, "metrics": c}]) == []


def test_auto_sizes_drop_nothing_on_the_hand_scene():
    """The hand scene above with every buffer 'auto': pair_group = min(N, 16) = 6 >= N forms all 21
    pairs, K = 16 N = 96 keeps them, and N delay slots leave no cover member without a delay."""
    auto = dict(max_points="auto", pair_group="auto", max_rerouted="auto", max_delayed="auto")
    cfg = SteamConfig(spatial=False, emergent=False, horizon=2, **auto)
    assert cfg.sizes(6) == (96, 6, 6, 6) and cfg.sizes(160) == (2560, 16, 160, 160)
    assert SteamConfig().sizes(160) == cfg.sizes(160)  # 'auto' is the default
    assert SteamConfig(**FIXED_BUFFERS).sizes(160) == (128, 4, 64, 16)  # fixed sizes stay as given
    c, diag = _one_update_counters(cfg, np.zeros((5, 5), bool), [(1, 2), (3, 2), (2, 1), (2, 3), (0, 2), (2, 0)],
                                   [(2, 2)] * 6)
    assert int(diag.cover_size) >= 3
    assert c == {"steam_points_found": 21, "steam_points_kept": 21, "steam_reroutes_dropped": 0,
                 "steam_delays_dropped": 0, "steam_pairs_unformed": 0, "steam_reroutes": 0,
                 "steam_delays": int(diag.cover_size), "steam_spatial_points": 0, "steam_detour": 0,
                 "steam_reroutes_rejected": 0}
    for bad in ({"max_points": "many"}, {"max_rerouted": 0}, {"pair_group": 1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            SteamConfig(**bad)


CFG = EnvConfig("soft", "nothing", 24, 5)
# small buffers, and every point sent to the cover, so that every kind of drop happens on this cell
SMALL = SteamConfig(max_points=4, pair_group=2, max_rerouted=1, max_delayed=1, temporal_points="all", episode_steps=24)
LARGE = SteamConfig(max_points=2048, pair_group=32, max_rerouted=64, max_delayed=32, episode_steps=24)


@pytest.fixture(scope="module")
def cell():
    m = maps.benchmark_maps("mazes")
    specs = evaluation.make_specs({k: m[k] for k in ["validation-mazes-seed-000"]}, [32], [0, 1])
    return specs, [evaluation.task_for_spec(s, CFG) for s in specs]


def _traced_sums(pol, task, key):
    """The counters as sums over the updates of the per-step diagnostics of one episode."""
    out = jax.jit(lambda t, k: runner.rollout(CFG, pol, pol.params, t, k, record=True, trace=lambda s: s.diag))(task, key)
    tr = jax.device_get(out.trace)
    new = np.diff(np.concatenate([[0], tr.num_updates])) > 0  # the steps at which an update ran
    assert new.sum() == int(out.policy_state.diag.num_updates) >= 2
    return {
        "steam_points_found": int(tr.points.num_found[new].sum()),
        "steam_points_kept": int(tr.points.valid[new].sum()),
        "steam_reroutes_dropped": int(tr.rerouted_dropped[new].sum()),
        "steam_delays_dropped": int(tr.delayed_overflow[new].sum()),
        "steam_pairs_unformed": int(tr.unpaired[new].sum()),
        "steam_reroutes": int(tr.rerouted[new].sum()),
        "steam_delays": int(tr.delayed[new].sum()),
        "steam_spatial_points": int(tr.point_spatial[new].sum()),
        "steam_detour": float(tr.point_detour[new].sum()),
        "steam_reroutes_rejected": int(tr.total_rejected.max()),  # a running total
    }


@pytest.mark.parametrize("cfg", [SMALL, LARGE], ids=["small-buffers", "large-buffers"])
def test_evaluation_records_carry_the_episode_sums(cell, cfg):
    specs, tasks = cell
    pol = wrap(make_greedy_policy(), cfg)
    recs = evaluation.evaluate_policy(CFG, pol, pol.params, specs, algorithm="greedy-STEAM", tasks=tasks, progress=False)
    for k, (rec, task) in enumerate(zip(recs, tasks)):
        assert rec["steam"] == config_record(cfg)  # the whole setting, traced values included
        got = {c: rec["metrics"][c] for c in COUNTERS}
        assert got == _traced_sums(pol, task, jax.random.fold_in(jax.random.PRNGKey(0), k))
        assert got["steam_points_found"] > 0
    total = report.steam_counter_sums(recs)
    table = evaluation.format_table(evaluation.summarize(recs, keys=("ISR",)), keys=("ISR",))
    if cfg is SMALL:
        assert all(total[c] > 0 for c in COUNTERS if c != "steam_reroutes_rejected")  # drops and work of every kind
        assert total["steam_points_found"] - total["steam_points_kept"] > total["steam_pairs_unformed"]
        (line,) = report.steam_warnings(recs)
        assert table.splitlines()[-1] == line
        assert line.startswith("WARNING: STEAM dropped ") and "raise max_points" in line and "raise pair_group" in line
        assert "raise max_rerouted" in line and "raise max_delayed" in line and "greedy-STEAM (2 episodes; at 32 agents)" in line
    else:
        assert total["steam_points_kept"] == total["steam_points_found"]
        assert total["steam_reroutes_dropped"] == total["steam_delays_dropped"] == total["steam_pairs_unformed"] == 0
        assert report.steam_warnings(recs) == [] and "WARNING" not in table


def test_records_without_steam_have_no_counters(cell):
    specs, tasks = cell
    pol = make_greedy_policy()
    recs = evaluation.evaluate_policy(CFG, pol, pol.params, specs, algorithm="greedy", tasks=tasks, progress=False)
    assert not any(c in r["metrics"] for r in recs for c in COUNTERS)
    assert report.steam_warnings(recs) == [] and "steam_counters" not in evaluation.summarize(recs)[0]
    assert not any("steam" in r for r in recs)
    # emergent-only STEAM predicts nothing: no diagnostics, no counters
    only = wrap(pol, SteamConfig(spatial=False, temporal=False))
    assert find_diagnostics(jax.eval_shape(lambda: only.init(only.params, _obs(tasks[0]), jax.random.PRNGKey(0)))) is None


def _obs(task):
    from steam_jax.types import Observation

    n = task.starts.shape[0]
    goals = jnp.asarray(task.goals[:, 0])
    return Observation(jnp.asarray(task.obstacles), jnp.asarray(task.starts), goals,
                       cost2go.distance_fields(jnp.asarray(task.obstacles), goals), jnp.ones((n,), bool),
                       jnp.full((n,), -1, jnp.int32), jnp.int32(0))


def test_policy_record_holds_every_field_and_the_traced_values():
    import dataclasses

    from steam_jax import sweep
    from steam_jax.shields import filtered_policy

    cfg = SteamConfig(max_points=32, on_target="finish")
    pol = wrap(make_greedy_policy(), cfg)
    rec = policy_record(pol, pol.params)
    assert rec["config"] == {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    assert rec["params"] == {"alpha": float(np.float32(0.3)), "gamma_time": 4.0, "gamma_dist": 4.0, "penalty": 1e4,
                             "phi_scale": 1.0, "tie_margin": 0.0, "eps": float(np.float32(1e-3)), "conflict_cost": 16.0}
    grid, labels, _ = sweep.make_param_grid(pol.params, {"alpha": [0.0, 1.0]})
    assert policy_record(pol, grid, 1)["params"]["alpha"] == 1.0 and policy_record(pol, grid, 0)["params"]["alpha"] == 0.0
    wrapped = filtered_policy(pol, [])
    assert policy_record(wrapped, wrapped.params) == rec  # found however nested
    assert policy_record(make_greedy_policy(), None) is None


def test_records_older_than_a_counter_still_sum_and_warn():
    """A results file written before the newer counters existed: the drop counters are summed and
    warned on as before, a counter that not every record carries is left out (not taken as 0)."""
    drops = {"steam_points_found": 5, "steam_points_kept": 4, "steam_reroutes_dropped": 0, "steam_delays_dropped": 0,
             "steam_pairs_unformed": 0}
    new = {**drops, **{k: 1 for k in COUNTERS if k not in drops}}
    recs = [{"algorithm": "a", "env_grid_search": {"num_agents": 4}, "metrics": m} for m in (drops, new)]
    assert report.steam_counter_sums(recs) == {k: 2 * v for k, v in drops.items()}
    assert report.steam_counter_sums(recs[1:]) == new
    (line,) = report.steam_warnings(recs)
    assert line.startswith("WARNING: STEAM dropped 2 of 10 congestion points")
