"""experiments/paper/run_paper.py: resume (a killed set restarts at the episode it stopped in and
never leaves a results file that looks complete), the dtype plumbing and the paired STEAM table.
Rollouts are replaced by a recording stand-in: this checks the script's bookkeeping, not the policy."""

from __future__ import annotations

import json

import pytest

from conftest import load_experiment


@pytest.fixture(scope="module")
def paper():
    return load_experiment("paper/run_paper.py", "run_paper")


def _fake_evaluate(calls, kill_on=None, kill_after=0, isr_shift=0.0):
    """Stands in for evaluation.run_arm: honours ``done`` / ``on_chunk`` (one episode per chunk) and,
    for ``kill_on``, is killed after ``kill_after`` new episodes."""
    def run_arm(env_config, arm, specs, tasks, *, done=None, on_chunk=None, **kw):
        algorithm = arm.alias
        steam = algorithm.endswith("-STEAM")
        out = []
        for k, s in enumerate(specs):
            if (0, k) in (done or {}):
                out.append(done[(0, k)])
                continue
            if algorithm == kill_on and sum(a == algorithm for a in calls) == kill_after:
                raise KeyboardInterrupt("killed")
            calls.append(algorithm)
            rec = {"algorithm": algorithm, "env_grid_search": {"map_name": s.map_name, "num_agents": s.num_agents, "seed": s.seed},
                   "metrics": {"CSR": float(steam), "ISR": 0.5 + 0.25 * steam + isr_shift, "SoC": 100.0 - 10 * steam, "makespan": 50.0,
                               "runtime_per_step": 0.0, "agent_density": 0.1}}
            if on_chunk:
                on_chunk({(0, k): rec})
            out.append(rec)
        return out
    return run_arm


def test_killed_set_resumes_at_its_arm_and_tables_pair_episodes(paper, tmp_path, monkeypatch):
    monkeypatch.setattr(paper.viz, "plot_vs_agents", lambda *a, **k: None)
    argv = ["--policy", "greedy", "--sets", "random", "--episodes", "2", "--out-dir", str(tmp_path)]
    calls = []
    # killed after 3 of the STEAM arm's 4 episodes (2 per agent count)
    monkeypatch.setattr(paper.evaluation, "run_arm", _fake_evaluate(calls, kill_on="greedy-STEAM", kill_after=3))
    with pytest.raises(KeyboardInterrupt):
        paper.main(argv)
    assert calls == ["greedy"] * 4 + ["greedy-STEAM"] * 3
    assert not (tmp_path / "random.json").exists()  # nothing that looks complete
    part = json.loads((tmp_path / "random.json.partial").read_text())
    assert {a: len(v) for a, v in part["arms"].items()} == {"greedy": 4, "greedy-STEAM": 3}

    calls.clear()
    monkeypatch.setattr(paper.evaluation, "run_arm", _fake_evaluate(calls))
    paper.main(argv)
    assert calls == ["greedy-STEAM"]  # the finished arm and the 3 finished episodes are reused, not rerun
    assert not (tmp_path / "random.json.partial").exists()
    data = json.loads((tmp_path / "random.json").read_text())
    assert sorted({r["algorithm"] for r in data["results"]}) == ["greedy", "greedy-STEAM"]
    assert data["plan"] == part["config"]  # the plan record the set was run under
    assert len(data["results"]) == 8
    md = (tmp_path / "paper_tables.md").read_text()
    # 2 episodes per agent count (64, 96), paired: CSR +1, ISR +0.25, SoC -10 on every episode
    assert "| 64 | 2 | +1.000 ± 0.000 | +0.250 ± 0.000 | -10.000 ± 0.000 | +0.000 ± 0.000 | +0.000 ± 0.000 |" in md
    assert "| 96 | 2 |" in md
    assert "## random (128 steps, 2 episodes per row)" in md  # the cell size, also when the set was just run

    calls.clear()
    paper.main(argv)  # complete set: reused whole
    assert calls == []


def test_dtype_is_refused_for_greedy_before_compute(paper, tmp_path, monkeypatch):
    monkeypatch.setattr(paper.evaluation, "run_arm", _fake_evaluate([], kill_on="greedy"))
    with pytest.raises(SystemExit, match="has no network"):
        paper.main(["--policy", "greedy", "--dtype", "bfloat16", "--sets", "random", "--out-dir", str(tmp_path)])
    with pytest.raises(SystemExit, match="unknown set"):
        paper.main(["--policy", "greedy", "--sets", "random,nope", "--out-dir", str(tmp_path)])
    assert list(tmp_path.iterdir()) == []


def test_checkpoint_path_is_the_callers_and_checked_first(paper, tmp_path, monkeypatch):
    """A relative --checkpoint is resolved against the working directory (not experiments/paper/configs),
    and a missing one stops the run before anything is evaluated."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.msgpack").write_bytes(b"")
    cfg = paper.load("random", "mapf-gpt", "c.msgpack", "bfloat16")
    assert {a.checkpoint for a in cfg.algorithms} == {str(tmp_path / "c.msgpack")}
    assert {a.dtype for a in cfg.algorithms} == {"bfloat16"}
    monkeypatch.setattr(paper.evaluation, "run_arm", _fake_evaluate([], kill_on="mapf-gpt"))
    with pytest.raises(SystemExit, match="no such file"):
        paper.main(["--policy", "mapf-gpt", "--checkpoint", "gone.msgpack", "--out-dir", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def test_compare_pairs_per_arm_over_the_episodes_both_played(paper, tmp_path, monkeypatch):
    monkeypatch.setattr(paper.viz, "plot_vs_agents", lambda *a, **k: None)
    monkeypatch.setattr(paper.evaluation, "run_arm", _fake_evaluate([]))
    paper.main(["--policy", "greedy", "--sets", "random", "--episodes", "1", "--out-dir", str(tmp_path / "old")])
    # the new run: 2 episodes per agent count (the old one has 1), ISR 0.125 higher on every episode
    monkeypatch.setattr(paper.evaluation, "run_arm", _fake_evaluate([], isr_shift=0.125))
    with pytest.raises(SystemExit, match="NAME=DIR"):
        paper.main(["--policy", "greedy", "--sets", "random", "--out-dir", str(tmp_path / "new"), "--compare", "old"])
    with pytest.raises(SystemExit, match="no directory"):
        paper.main(["--policy", "greedy", "--sets", "random", "--out-dir", str(tmp_path / "new"),
                    "--compare", f"old={tmp_path / 'gone'}"])
    assert not (tmp_path / "new").exists()  # refused before any compute
    paper.main(["--policy", "greedy", "--sets", "random", "--episodes", "2", "--out-dir", str(tmp_path / "new"),
                "--compare", f"old={tmp_path / 'old'}"])
    md = (tmp_path / "new" / "paper_tables.md").read_text()
    # one pair per (arm, agent count): CSR equal, ISR +0.125, SoC and density equal
    for arm in ("greedy", "greedy-STEAM"):
        for n in (64, 96):
            assert f"| {arm} | {n} | 1 | +0.000 ± 0.000 | +0.125 ± 0.000 | +0.000 ± 0.000 | +0.000 ± 0.000 |" in md


def test_a_partial_set_of_another_steam_setting_is_refused(paper, tmp_path, monkeypatch):
    """The plan record holds each STEAM arm's whole setting (every SteamConfig field, the traced values):
    a partial set written under another one is refused naming the field, not resumed or overwritten."""
    monkeypatch.setattr(paper.viz, "plot_vs_agents", lambda *a, **k: None)
    argv = ["--policy", "greedy", "--sets", "random", "--episodes", "1", "--out-dir", str(tmp_path)]
    monkeypatch.setattr(paper.evaluation, "run_arm", _fake_evaluate([], kill_on="greedy-STEAM", kill_after=1))
    with pytest.raises(KeyboardInterrupt):
        paper.main(argv)
    path = tmp_path / "random.json.partial"
    part = json.loads(path.read_text())
    setting = part["config"]["arms"][1]["steam"]
    assert setting["config"]["episode_steps"] == 128 and setting["config"]["on_target"] == "nothing"
    assert setting["params"]["gamma_time"] == 4.0
    setting["config"]["max_points"] = 64  # as if the default had been 64 when the run was interrupted
    path.write_text(json.dumps(part))
    calls = []
    monkeypatch.setattr(paper.evaluation, "run_arm", _fake_evaluate(calls))
    with pytest.raises(SystemExit, match=r"arms\[1\]\.steam\.config\.max_points: stored 64, requested 'auto'"):
        paper.main(argv)
    assert calls == [] and json.loads(path.read_text()) == part
