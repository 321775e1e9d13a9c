"""experiments/paper/primal2_protocol.py: cells, episodes, derived metrics and resume rules (no rollouts)."""

from __future__ import annotations

import json
import types

import pytest
from conftest import load_experiment

from steam_jax import maps


@pytest.fixture(scope="module")
def proto():
    return load_experiment("paper/primal2_protocol.py", "primal2_protocol")


def test_agent_cells_parse_or_exit_naming_the_text(proto):
    assert proto.parse_agent_cells("32:16,64:8") == [(32, 16), (64, 8)]
    for bad in ("32:x", "32", "32:0", ""):
        with pytest.raises(SystemExit, match=repr(bad)):
            proto.parse_agent_cells(bad)


def test_paper_table_is_complete_and_matches_the_protocol(proto):
    for s, counts in proto.AGENTS.items():
        assert tuple(sorted(proto.PAPER[s])) == counts
        for row in proto.PAPER[s].values():
            assert set(row) == {"CSR", "makespan", "runtime", "reward"}
    assert proto.PAPER["dense_mazes"][160]["CSR"] == ((0.19, 0.07), (0.34, 0.08))
    assert proto.PAPER["warehouse"][192]["reward"] == ((561.11, 14.42), (472.95, 13.74))


def test_plan_runs_paper_arms_first_and_shields_on_the_two_densest_cells(proto):
    jobs = proto.plan(["dense_mazes", "warehouse"], None, "densest2")
    first_shield = next(i for i, j in enumerate(jobs) if j[2][2] is not None)
    assert all(j[2][2] is None for j in jobs[:first_shield]) and len(jobs[:first_shield]) == 2 * 2 * 5
    shielded = {(j[0], j[1]) for j in jobs if j[2][2] is not None}
    assert shielded == {("dense_mazes", 146), ("dense_mazes", 160), ("warehouse", 184), ("warehouse", 192)}
    assert len(jobs) == 20 + 4 * 2
    assert len(proto.plan(["warehouse"], (4,), "none")) == 2


def test_cells_share_episodes_across_arms_and_agent_counts(proto):
    a = proto.cell_specs("dense_mazes", 32, 3)
    b = proto.cell_specs("dense_mazes", 160, 3)
    assert [(s.map_name, s.map_str, s.seed) for s in a] == [(s.map_name, s.map_str, s.seed) for s in b]
    assert a[0].map_str == maps.primal2_maze_map(1000, 40, (1, 21), (0.3, 0.8))
    assert len({s.map_str for s in a}) == 3 and [s.seed for s in a] == [0, 1, 2]
    # another first seed: a disjoint maze set (a selection set apart from the benchmark cells), same keys
    c = proto.cell_specs("dense_mazes", 32, 2, first_seed=500_000)
    assert c[1].map_str == maps.primal2_maze_map(500_001, 40, (1, 21), (0.3, 0.8)) and [s.seed for s in c] == [0, 1]
    assert not {s.map_str for s in c} & {s.map_str for s in a} and c[0].map_name == "primal2-maze-40-seed-500000"
    w = proto.cell_specs("warehouse", 128, 2)
    assert [s.seed for s in w] == [0, 1] and w[0].map_str == maps.benchmark_maps("warehouse")["wfi_warehouse"]


def test_paired_table_pairs_each_arm_with_its_reference(proto):
    def rec(alg, map_name, csr, isr, soc):
        return {"algorithm": alg, "env_grid_search": {"map_name": map_name, "num_agents": 4, "seed": 0},
                "metrics": {"CSR": csr, "ISR": isr, "makespan": 10.0, "SoC": soc, "primal2_reward_stale": 0.0}}
    recs = [rec("p", "m0", 0.0, 0.5, 40.0), rec("p", "m1", 1.0, 1.0, 20.0),
            rec("p+STEAM", "m1", 1.0, 1.0, 18.0), rec("p+STEAM", "m0", 1.0, 1.0, 30.0),
            rec("p+CS-PIBT", "m0", 0.0, 0.25, 44.0)]
    text = proto.paired_table(recs, "dense_mazes", "p")
    # STEAM - alone over m0 and m1: CSR +1 / 0, ISR +0.5 / 0, SoC -10 / -2
    ci = lambda a, b: proto.evaluation.mean_ci([a, b])[1]  # noqa: E731
    assert f"| 4 | p+STEAM - p | 2 | +0.500±{ci(1, 0):.3f} | +0.250±{ci(0.5, 0):.3f} | +0.0±0.0 | -6.0±{ci(-10, -2):.1f} |" in text
    assert "| 4 | p+CS-PIBT - p | 1 | +0.000±0.000 | -0.250±0.000 |" in text  # only m0 is shared
    assert "p+CS-PIBT+STEAM" not in text  # no such arm ran


def test_finish_metrics(proto):
    rec = {"metrics": {"steps": 37.0, "ep_length": 20.5, "CSR": 0.0}, "env_grid_search": {"num_agents": 4}}
    m = proto.finish_metrics(rec)["metrics"]
    assert m["makespan"] == 37.0 and m["SoC"] == 82.0


def test_resume_refuses_other_settings_and_writes_nothing_without_cells(proto, tmp_path, capsys):
    out = tmp_path / "p.json"  # a cell this run asks for again, stored without (or under another) plan record
    out.write_text(json.dumps({"cells": [{"set": "dense_mazes", "num_agents": 4, "algorithm": "greedy", "records": []}]}))
    with pytest.raises(SystemExit, match="was made with another setting; its cell dense_mazes-4 greedy differs"):
        proto.main(["--policy", "greedy", "--episodes", "2", "--agents", "4", "--out", str(out)])
    fresh = tmp_path / "q.json"
    proto.main(["--policy", "greedy", "--episodes", "2", "--agents", "4", "--time-budget", "-1", "--out", str(fresh)])
    assert not fresh.exists()  # no cell finished: no file that could look like results
    assert "Not run (time budget): dense_mazes-4 greedy" in capsys.readouterr().out
    for bad in (["--agents", "x"], ["--agents", "0"], ["--episodes", "0"], ["--sets", "random"]):
        with pytest.raises(SystemExit):
            proto.main(["--policy", "greedy", "--out", str(tmp_path / "r.json"), *bad])


def test_a_rerun_resumes_the_finished_cells(proto, tmp_path, capsys, monkeypatch):
    """The stored setting round-trips through JSON (tuples come back as lists) and still matches."""
    out = tmp_path / "p.json"
    args = ["--policy", "greedy", "--episodes", "1", "--agents", "4", "--sets", "dense_mazes", "--max-steps", "8",
            "--shield-cells", "none", "--out", str(out)]
    # a clock that stands still until the first cell has started, then jumps by 100 s: the budget stops
    # the second cell whatever the machine's speed (a warm compile cache finishes a cell in under 0.5 s)
    calls = []
    clock = types.SimpleNamespace(time=lambda: 0.0 if calls.append(1) or len(calls) <= 2 else 100.0)
    monkeypatch.setattr(proto, "time", clock)  # the script's own clock only
    proto.main([*args, "--time-budget", "0.5"])  # the first cell starts at once; the budget stops the second
    monkeypatch.undo()
    first = json.loads(out.read_text())
    assert [c["algorithm"] for c in first["cells"]] == ["greedy"]
    proto.main([*args, "--time-budget", "-1"])  # resumes: keeps the cell, starts none
    assert json.loads(out.read_text()) == first
    assert "Not run (time budget): dense_mazes-4 greedy+STEAM" in capsys.readouterr().out
    # each cell keeps its plan record: the env and episodes, the arm's whole setting
    plan = first["cells"][0]["plan"]
    assert plan["env"]["on_target"] == "finish" and plan["env"]["max_episode_steps"] == 8
    assert [m for m, _ in plan["maps"]] == ["primal2-maze-40-seed-1000"] and (plan["agents"], plan["seeds"]) == ([4], [0])
    assert plan["arms"][0]["steam"] is None
    plan["env"]["max_episode_steps"] = 16  # as if the cell had been run with --max-steps 16
    out.write_text(json.dumps(first))
    with pytest.raises(SystemExit, match=r"env\.max_episode_steps: stored 16, requested 8"):
        proto.main([*args, "--time-budget", "-1"])


def test_lifelong_cells_are_paired_and_resume(tmp_path, capsys):
    """experiments/paper/primal2_lifelong.py on one tiny cell: both arms run the same restart episodes,
    the paired column is their throughput difference, and a rerun computes nothing."""
    life = load_experiment("paper/primal2_lifelong.py", "primal2_lifelong")
    out = tmp_path / "l.json"
    args = ["--policy", "greedy", "--episodes", "1", "--agents-mazes", "4", "--sets", "dense_mazes",
            "--max-steps", "12", "--out", str(out)]
    life.main(args)
    data = json.loads(out.read_text())
    assert {c["plan"]["env"]["on_target"] for c in data["cells"]} == {"restart"}
    steam = {c["algorithm"]: c["plan"]["arms"][0]["steam"] for c in data["cells"]}
    assert steam["greedy"] is None and steam["greedy+STEAM"]["config"]["on_target"] == "restart"
    a, b = ({c["algorithm"]: c["records"][0] for c in data["cells"]}[k] for k in ("greedy", "greedy+STEAM"))
    assert a["env_grid_search"]["map_name"] == b["env_grid_search"]["map_name"] and a["env_grid_search"]["seed"] == 0
    diff = b["metrics"]["avg_throughput"] - a["metrics"]["avg_throughput"]
    assert f"{diff:+.3f}±0.000" in capsys.readouterr().out
    life.main([*args, "--time-budget", "-1"])
    assert json.loads(out.read_text()) == data
    with pytest.raises(SystemExit, match="agents-mazes"):
        life.main([*args[:5], "x", *args[6:]])
