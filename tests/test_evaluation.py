"""Evaluation harness, configs and CLI: results layout, chunking invariance, multi-device identity,
bad input rejected before any compute, atomic result files."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from conftest import host_devices_env
from steam_jax import cli, eval_config, evaluation, maps
from steam_jax.env import EnvConfig
from steam_jax.policies.greedy import make_greedy_policy

CFG = EnvConfig("soft", "nothing", 24, 5)


@pytest.fixture(scope="module")
def specs():
    m = maps.benchmark_maps("mazes")
    names = ["validation-mazes-seed-000", "validation-mazes-seed-001", "validation-mazes-seed-002"]
    specs = evaluation.make_specs({k: m[k] for k in names}, [6, 10], [0, 1])
    return specs + [specs[0]]  # the same task again: only its key (episode index 12) differs


# Sampled actions plus the stall escape (random moves) and the CS-PIBT shield (random priorities):
# every episode's key matters, so invariance to chunking / devices checks the per-episode keys.
SAMPLED = dict(action_mode="sample", filters=evaluation.make_filters("cs-pibt", 2))


@pytest.fixture(scope="module")
def greedy_results(specs):
    pol = make_greedy_policy()
    return evaluation.evaluate_policy(CFG, pol, pol.params, specs, algorithm="greedy", chunk_size=4, progress=False, **SAMPLED)


def _metrics(records):
    return [{k: v for k, v in r["metrics"].items() if not k.startswith("runtime")} for r in records]


def test_results_layout_matches_pogema_toolbox(greedy_results, specs):
    assert len(greedy_results) == len(specs) == 13
    spec_key = lambda s: str({"map_name": s.map_name, "num_agents": s.num_agents, "seed": s.seed})  # noqa: E731
    for r, s in zip(sorted(greedy_results, key=lambda r: str(r["env_grid_search"])), sorted(specs, key=spec_key)):
        # the toolbox's three keys, plus the action selection used (ignored by the toolbox's views)
        assert set(r) == {"metrics", "env_grid_search", "algorithm", "action_mode", "temperature"}
        assert r["action_mode"] == "sample" and r["temperature"] == 1.0
        assert set(r["env_grid_search"]) == {"map_name", "num_agents", "seed"}
        for k in ("CSR", "ISR", "SoC", "makespan", "runtime", "runtime_per_step", "agent_density"):
            assert k in r["metrics"]
        assert 0.0 <= r["metrics"]["ISR"] <= 1.0
    json.dumps(greedy_results)  # serialisable


def test_chunking_does_not_change_results(greedy_results, specs):
    pol = make_greedy_policy()
    other = evaluation.evaluate_policy(CFG, pol, pol.params, specs, algorithm="greedy", chunk_size=5, progress=False, **SAMPLED)
    assert [r["env_grid_search"] for r in other] == [r["env_grid_search"] for r in greedy_results]
    assert _metrics(other) == _metrics(greedy_results)  # every metric of every episode
    # ...and the keys are really used: the repeated task (another episode key) ran differently
    assert specs[12] == specs[0] and _metrics(greedy_results)[12] != _metrics(greedy_results)[0]


def test_mean_ci_hand_computed():
    m, c = evaluation.mean_ci([1.0, 2.0, 3.0, 4.0])
    assert m == 2.5 and c == pytest.approx(1.96 * np.std([1, 2, 3, 4], ddof=1) / 2)
    assert evaluation.mean_ci([5.0]) == (5.0, 0.0)


def _rec(map_name, n, seed, **metrics):
    return {"metrics": metrics, "env_grid_search": {"map_name": map_name, "num_agents": n, "seed": seed}}


def test_table_keys_show_primal2_reward_only_for_primal2():
    assert evaluation.table_keys("nothing", ["mapf-gpt"]) == evaluation.METRIC_KEYS
    assert evaluation.table_keys("finish", ["greedy"]) == ("CSR", "ISR", "ep_length", "runtime_per_step", "agent_density")
    assert evaluation.table_keys("finish", ["greedy", "primal2"]) == evaluation.TABLE_KEYS["finish"]
    assert "primal2_reward" in evaluation.table_keys("restart", ["primal2"])


def test_paired_differences_pair_by_episode_not_by_order():
    ref = [_rec("a", 4, 0, ISR=0.5, CSR=0.0), _rec("b", 4, 0, ISR=0.25, CSR=0.0), _rec("c", 4, 0, ISR=1.0, CSR=1.0)]
    # arm in another order, one episode the reference lacks, and one at another agent count
    arm = [_rec("b", 4, 0, ISR=0.75, CSR=1.0), _rec("a", 4, 0, ISR=1.0, CSR=1.0), _rec("d", 4, 0, ISR=0.0, CSR=0.0),
           _rec("c", 8, 0, ISR=0.0, CSR=0.0)]
    d = evaluation.paired_differences(arm, ref, ("ISR", "CSR"))
    assert d["n"] == 2  # a and b only
    assert d["ISR"] == evaluation.mean_ci([0.5, 0.5]) == (0.5, 0.0)
    assert d["CSR"] == (1.0, 0.0)
    assert evaluation.paired_differences(arm[2:], ref, ("ISR",)) is None
    with pytest.raises(ValueError, match="appears twice in the ref records"):
        evaluation.paired_differences(arm, ref + ref[:1], ("ISR",))


def test_multi_device_results_identical_to_one_device(tmp_path):
    """Run in a subprocess: the host-device-count flag must be set before jax starts."""
    script = textwrap.dedent(
        """
        import json, sys, jax
        from steam_jax import evaluation, maps
        from steam_jax.env import EnvConfig
        from steam_jax.policies.greedy import make_greedy_policy
        assert len(jax.devices()) == 4, jax.devices()
        m = maps.benchmark_maps("random")
        specs = evaluation.make_specs({k: m[k] for k in list(m)[:3]}, [8], [0, 1])
        pol = make_greedy_policy()
        cfg = EnvConfig("soft", "nothing", 16, 5)
        kw = dict(algorithm="g", chunk_size=4, progress=False, action_mode="sample",
                  filters=evaluation.make_filters("cs-pibt", 2))
        one = evaluation.evaluate_policy(cfg, pol, pol.params, specs, **kw)
        four = evaluation.evaluate_policy(cfg, pol, pol.params, specs, devices=jax.devices(), **kw)
        strip = lambda rs: [{k: v for k, v in r["metrics"].items() if not k.startswith("runtime")} for r in rs]
        print(json.dumps([strip(one) == strip(four), len(one)]))
        """
    )
    env = host_devices_env(4)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    same, n = json.loads(out.stdout.strip().splitlines()[-1])
    assert same and n == 6


def test_atomic_write_leaves_no_partial_file(tmp_path):
    from steam_jax._io import atomic_write

    path = tmp_path / "r.json"

    def half_then_fail(f):  # the write dies after bytes reached the (temporary) file
        f.write(b'[{"metrics": {"CSR": 1.0')
        f.flush()
        assert any(n.endswith(".tmp") for n in os.listdir(tmp_path))  # the temporary file holds them
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(path, half_then_fail)
    assert os.listdir(tmp_path) == []  # neither the target nor the temporary file
    evaluation.write_json_atomic(str(path), [1, 2])
    with pytest.raises(KeyboardInterrupt):
        atomic_write(path, half_then_fail)
    assert json.loads(path.read_text()) == [1, 2] and os.listdir(tmp_path) == ["r.json"]  # old file intact


# ---------------------------------------------------------------- bad input, before any compute


def test_unknown_map_name_is_rejected():
    with pytest.raises(ValueError, match="matches no map"):
        eval_config.select_maps({"a": "..\n.."}, ["nope-.*"])


def test_config_unknown_key_and_wrong_type():
    base = {"environment": {"num_agents": 8}, "algorithms": {"g": {"name": "greedy"}}}
    with pytest.raises(ValueError, match="unknown environment key"):
        eval_config.parse_config({**base, "environment": {"num_agentz": 8}})
    with pytest.raises(ValueError, match="unknown key.*algorithms.g"):
        eval_config.parse_config({**base, "algorithms": {"g": {"name": "greedy", "alpah": 1}}})
    with pytest.raises(ValueError, match="expected integers"):
        eval_config.parse_config({**base, "environment": {"num_agents": {"grid_search": ["8"]}}})
    with pytest.raises(ValueError, match="unknown STEAM key"):
        eval_config.parse_config({**base, "algorithms": {"g": {"name": "greedy", "steam": {"alfa": 1}}}})
    with pytest.raises(ValueError, match="unknown top-level"):
        eval_config.parse_config({**base, "enviroment": {}})
    with pytest.raises(ValueError, match="name 'ppo' is unknown"):
        eval_config.parse_config({**base, "algorithms": {"g": {"name": "ppo"}}})
    cfg = eval_config.parse_config({**base, "algorithms": {"g": {"name": "greedy", "parallel_backend": "dask"}}})
    assert cfg.num_agents == (8,) and cfg.algorithms[0].policy == "greedy"


def test_out_dir_of_another_config_is_rejected(tmp_path, capsys):
    cfg_a = tmp_path / "a.yaml"
    cfg_b = tmp_path / "b.yaml"
    body = (
        "maps: benchmark:mazes\nenvironment:\n  max_episode_steps: 4\n  num_agents: 2\n"
        "  map_name: {grid_search: ['validation-mazes-seed-000']}\nalgorithms:\n  g: {name: greedy}\n"
    )
    cfg_a.write_text(body)
    cfg_b.write_text(body.replace("num_agents: 2", "num_agents: 3"))
    out = tmp_path / "out"
    assert cli.main(["eval", "--config", str(cfg_a), "--out-dir", str(out), "--quiet"]) == 0
    assert json.loads((out / "g.json").read_text())[0]["env_grid_search"]["num_agents"] == 2
    before = sorted(os.listdir(out))
    assert cli.main(["eval", "--config", str(cfg_b), "--out-dir", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "holds results of another config" in err and "agents: stored [2], requested [3]" in err
    assert sorted(os.listdir(out)) == before


def test_cli_errors_are_clear(capsys):
    assert cli.main(["eval", "--benchmark", "mazes", "--map-names", "zzz", "--quiet"]) == 2
    assert "matches no map" in capsys.readouterr().err
    assert cli.main(["eval", "--benchmark", "mazes", "--map-names", "validation-mazes-seed-000", "--agents", "100000", "--quiet"]) == 2
    assert "cannot place 100000 agents" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["eval", "--benchmark", "mazes", "--seeds", "5:2"])


def test_lettered_map_with_unreachable_goal_is_refused(tmp_path, capsys):
    # agent 0 ('a') reaches 'A'; agent 1 ('b') starts left of the wall and its 'B' is right of it
    split = "aA#.B\nb.#.."
    with pytest.raises(ValueError, match=r"map 'split': agent 1 \('b'\): its goal 'B' at \(row 0, col 4\) is "
                                         r"unreachable from its start 'b' at \(row 1, col 0\)"):
        evaluation.task_for_spec(evaluation.EpisodeSpec("split", split, 2, 0), CFG)
    ok = evaluation.task_for_spec(evaluation.EpisodeSpec("ok", "aA#.B\nb...#", 2, 0), CFG)
    assert np.asarray(ok.starts).tolist() == [[0, 0], [1, 0]] and np.asarray(ok.goals)[:, 0].tolist() == [[0, 1], [0, 4]]
    f = tmp_path / "maps.yaml"
    f.write_text("split: |-\n  aA#.B\n  b.#..\n")
    assert cli.main(["eval", "--maps", str(f), "--quiet"]) == 2
    assert "agent 1 ('b'): its goal 'B' at (row 0, col 4)" in capsys.readouterr().err


def test_cli_eval_writes_results(tmp_path, capsys):
    out = tmp_path / "res.json"
    rc = cli.main(["eval", "--benchmark", "random", "--map-names", "validation-random-seed-00[01]", "--agents", "4",
                   "--max-steps", "16", "--out", str(out), "--quiet"])
    assert rc == 0
    table = capsys.readouterr().out
    assert "| greedy | 4 | 2 |" in table
    recs = json.loads(out.read_text())
    assert [r["env_grid_search"]["map_name"] for r in recs] == ["validation-random-seed-000", "validation-random-seed-001"]


# ---------------------------------------------------------------- task bundles (no pogema needed)

def _no_pogema(*a, **k):
    raise AssertionError("task_for_spec (pogema) was called although the tasks were given")


def test_task_bundle_evaluates_exactly_as_pogema_tasks(tmp_path, greedy_results, specs, monkeypatch):
    some = specs[:2]  # one agent count: one compile; episode k keeps its key, so it must equal run k above
    path = evaluation.save_task_bundle(tmp_path / "b.npz", some, CFG)
    monkeypatch.setattr(evaluation, "task_for_spec", _no_pogema)  # as on a machine without pogema
    tasks = evaluation.load_task_bundle(path, some, CFG)
    pol = make_greedy_policy()
    got = evaluation.evaluate_policy(CFG, pol, pol.params, some, algorithm="greedy", chunk_size=4, progress=False,
                              tasks=tasks, **SAMPLED)
    assert [r["env_grid_search"] for r in got] == [r["env_grid_search"] for r in greedy_results[:2]]
    assert _metrics(got) == _metrics(greedy_results[:2])


def test_task_bundle_refuses_what_it_does_not_hold(tmp_path, specs):
    path = evaluation.save_task_bundle(tmp_path / "b.npz", specs[:2], CFG)
    ref = [evaluation.task_for_spec(s, CFG) for s in specs[:2]]
    for t, r in zip(evaluation.load_task_bundle(path, specs[1::-1], CFG)[::-1], ref):  # any order, by spec
        for f in ("obstacles", "starts", "goals", "map_shape"):
            np.testing.assert_array_equal(getattr(t, f), getattr(r, f))
    with pytest.raises(ValueError, match="env settings"):
        evaluation.load_task_bundle(path, specs[:2], EnvConfig("soft", "nothing", 32, 5))
    with pytest.raises(ValueError, match="has no task for map 'validation-mazes-seed-000' with 10 agents and seed 0"):
        evaluation.load_task_bundle(path, specs[:3], CFG)
    other_text = evaluation.EpisodeSpec(specs[0].map_name, specs[0].map_str + "\n", specs[0].num_agents, specs[0].seed)
    with pytest.raises(ValueError, match="map text differs"):
        evaluation.load_task_bundle(path, [other_text], CFG)
    with pytest.raises(ValueError, match="does not exist"):
        evaluation.load_task_bundle(tmp_path / "missing.npz", specs[:1], CFG)
    pol = make_greedy_policy()
    tasks = evaluation.load_task_bundle(path, specs[:2], CFG)
    with pytest.raises(ValueError, match="got 1 tasks for 2 episode specs"):
        evaluation.evaluate_policy(CFG, pol, pol.params, specs[:2], tasks=tasks[:1], algorithm="greedy", progress=False)
    with pytest.raises(ValueError, match="task 0 has 6 agents"):
        evaluation.evaluate_policy(CFG, pol, pol.params, [specs[2]], tasks=tasks[:1], algorithm="greedy", progress=False)
