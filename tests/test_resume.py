"""Resumable evaluation: a killed ``steam-jax eval --out`` keeps its finished chunks in OUT.partial,
``--resume`` continues, and the final file equals an uninterrupted run's episode for episode; a resume
with other settings is refused naming the difference."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from steam_jax import cli, resumable

# 4 maps x 2 agent counts x 3 seeds = 24 episodes, one per chunk; sampled greedy + stall escape, so
# every episode's key matters. Two agent counts = two compiles: the second one leaves a window in which
# the run is surely unfinished when we kill it.
ARGS = ["eval", "--generator", "random", "--size", "8", "--num-maps", "4", "--agents", "2", "--agents", "3",
        "--seeds", "0:3", "--max-steps", "12", "--chunk-size", "1", "--action-mode", "sample",
        "--stall-escape", "2", "--quiet"]
TOTAL = 24


def _strip(records):
    """Records without the measured wall times (the only fields that may differ between runs)."""
    return [{**r, "metrics": {k: v for k, v in r["metrics"].items() if not k.startswith("runtime")}} for r in records]


def _kill_when_partial(out, timeout=300.0):
    part = resumable.partial_path(out)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, "-m", "steam_jax.cli", *ARGS, "--out", str(out)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    try:
        while not part.exists():
            if proc.poll() is not None:
                pytest.fail(f"eval ended (rc {proc.returncode}) before writing {part}: {proc.stderr.read()[-2000:]}")
            if time.time() - t0 > timeout:
                pytest.fail("no partial file after {timeout} s")
            time.sleep(0.01)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stderr.close()


def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path, capsys):
    out = tmp_path / "res.json"
    _kill_when_partial(out)
    part = resumable.partial_path(out)
    assert not out.exists(), "the final file must not exist before the run completes"
    stored = json.loads(part.read_text())  # atomic writes: always complete JSON
    assert stored["format"] == resumable.FORMAT and not part.name.endswith(".json")
    n_done = sum(len(v) for v in stored["arms"].values())
    assert 1 <= n_done < TOTAL, n_done

    # without --resume the interrupted run is never overwritten
    assert cli.main([*ARGS, "--out", str(out)]) == 2
    assert "pass --resume" in capsys.readouterr().err
    # other settings are refused, naming each difference
    assert cli.main([*ARGS[:-1], "--seeds", "0:4", "--out", str(out), "--resume", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "seeds: stored [0, 1, 2], requested [0, 1, 2, 3]" in err
    bad = [a if a != "sample" else "argmax" for a in ARGS]
    assert cli.main([*bad, "--out", str(out), "--resume"]) == 2
    assert "arms[0].action_mode: stored 'sample', requested 'argmax'" in capsys.readouterr().err
    assert json.loads(part.read_text()) == stored  # refusals leave the partial file alone

    assert cli.main([*ARGS, "--out", str(out), "--resume"]) == 0
    assert f"resuming: {n_done} finished episode records" in capsys.readouterr().out
    assert not part.exists()
    resumed = json.loads(out.read_text())

    straight = tmp_path / "straight.json"
    assert cli.main([*ARGS, "--out", str(straight)]) == 0
    want = json.loads(straight.read_text())
    assert len(want) == TOTAL
    assert _strip(resumed) == _strip(want)  # same episodes, same order, same metrics
    # the kept chunks really were kept (not recomputed): their runtimes are the stored ones
    kept = {(li, k): rec for li, k, rec in stored["arms"]["greedy+stall2"]}
    assert all(resumed[k]["metrics"]["runtime"] == rec["metrics"]["runtime"] for (_, k), rec in kept.items())


def test_config_diff_names_fields():
    a = {"env": {"max_episode_steps": 12}, "arms": [{"alias": "g", "steam": None}], "seeds": [0, 1]}
    b = {"env": {"max_episode_steps": 16}, "arms": [{"alias": "g", "steam": {"alpha": 0.3}}], "seeds": (0, 1)}
    assert resumable.config_diff(a, a) == [] and resumable.config_diff(a, {**a, "seeds": (0, 1)}) == []
    assert resumable.config_diff(a, b) == [
        "arms[0].steam: stored null, requested absent",
        "arms[0].steam.alpha: stored absent, requested 0.3",
        "env.max_episode_steps: stored 12, requested 16",
    ]


def test_config_out_dir_resume_reuses_finished_algorithms(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("maps: {generator: random, size: 8, count: 1}\nenvironment:\n  max_episode_steps: 6\n"
                   "  num_agents: 2\nalgorithms:\n  a: {name: greedy}\n  b: {name: greedy, stall_escape: 2}\n")
    out = tmp_path / "out"
    assert cli.main(["eval", "--config", str(cfg), "--out-dir", str(out), "--quiet"]) == 0
    mtime = (out / "a.json").stat().st_mtime_ns
    os.unlink(out / "b.json")
    # an interrupted b: its partial file (keyed on the plan's record, as the manifest) is what --resume continues from
    plan = json.loads((out / "config_fingerprint.json").read_text())["plan"]
    assert [a["alias"] for a in plan["arms"]] == ["a", "b"] and plan["arms"][1]["stall_escape"] == 2
    resumable.PartialRun(out / "b.json", plan).add("b", {})
    assert cli.main(["eval", "--config", str(cfg), "--out-dir", str(out), "--quiet"]) == 2
    assert "pass --resume" in capsys.readouterr().err
    assert cli.main(["eval", "--config", str(cfg), "--out-dir", str(out), "--quiet", "--resume"]) == 0
    assert (out / "a.json").stat().st_mtime_ns == mtime  # finished earlier: reused, not rerun
    assert json.loads((out / "b.json").read_text())[0]["algorithm"] == "b"
    assert sorted(os.listdir(out)) == ["a.json", "b.json", "config_fingerprint.json"]


def _interrupted(monkeypatch):
    """Stands in for evaluation.run_arm: finishes one episode (handed to ``on_chunk``, with the
    record's STEAM setting as it writes it), then the run is killed."""
    from steam_jax import evaluation, steam

    def run_arm(env_config, arm, specs, tasks, *, on_chunk=None, **kw):
        rec = {"algorithm": arm.alias, "metrics": {}, "steam": steam.policy_record(arm.policy, arm.params)}
        if on_chunk:
            on_chunk({(0, 0): rec})
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(evaluation, "run_arm", run_arm)


STEAM_ARGS = ["eval", "--generator", "random", "--size", "8", "--num-maps", "1", "--agents", "2", "--seeds", "0:1",
              "--max-steps", "12", "--steam", "--quiet"]


def test_resume_refuses_another_steam_setting(tmp_path, capsys, monkeypatch):
    """The partial file holds every SteamConfig field and traced value: a changed flag, or a default
    that changed since the run was interrupted, is refused naming the field."""
    out = tmp_path / "res.json"
    _interrupted(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        cli.main([*STEAM_ARGS, "--out", str(out)])
    part = resumable.partial_path(out)
    stored = json.loads(part.read_text())
    setting = stored["config"]["arms"][0]["steam"]
    assert setting["config"]["max_points"] == "auto" and setting["config"]["episode_steps"] == 12
    assert setting["config"]["on_target"] == "nothing" and set(setting["params"]) >= {"alpha", "penalty", "eps"}
    assert cli.main([*STEAM_ARGS, "--steam-max-points", "64", "--out", str(out), "--resume"]) == 2
    assert "arms[0].steam.config.max_points: stored 'auto', requested 64" in capsys.readouterr().err
    setting["config"]["pair_group"] = 3  # as if the default had been 3 when the run was interrupted
    setting["params"]["alpha"] = 0.5
    part.write_text(json.dumps(stored))
    assert cli.main([*STEAM_ARGS, "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "arms[0].steam.config.pair_group: stored 3, requested 'auto'" in err
    assert "arms[0].steam.params.alpha: stored 0.5, requested 0.30000001192092896" in err


def test_config_resume_refuses_a_directory_of_another_steam_setting(tmp_path, capsys, monkeypatch):
    """The directory's manifest holds the plan's record, every SteamConfig field included: a finished
    arm is read back only under the same setting, a default changed since is refused naming it."""
    from steam_jax import evaluation, steam

    cfg = tmp_path / "c.yaml"
    cfg.write_text("maps: {generator: random, size: 8, count: 1}\nenvironment:\n  max_episode_steps: 6\n"
                   "  num_agents: 2\nalgorithms:\n  s: {name: greedy, steam: {alpha: 0.5}}\n")
    out = tmp_path / "out"

    calls = []

    def run_arm(env_config, arm, specs, tasks, **kw):
        calls.append(arm.alias)
        return [{"algorithm": arm.alias, "env_grid_search": {"num_agents": 2}, "metrics": {"CSR": 1.0, "ISR": 1.0},
                 "steam": steam.policy_record(arm.policy, arm.params)}]

    monkeypatch.setattr(evaluation, "run_arm", run_arm)
    assert cli.main(["eval", "--config", str(cfg), "--out-dir", str(out), "--quiet"]) == 0
    recs = json.loads((out / "s.json").read_text())
    assert recs[0]["steam"]["config"]["alpha"] == 0.5 and recs[0]["steam"]["config"]["episode_steps"] == 6
    assert cli.main(["eval", "--config", str(cfg), "--out-dir", str(out), "--quiet", "--resume"]) == 0  # same: reused
    assert calls == ["s"]
    marker = out / "config_fingerprint.json"
    manifest = json.loads(marker.read_text())
    manifest["plan"]["arms"][0]["steam"]["config"]["max_rerouted"] = 32  # a default that has changed since
    marker.write_text(json.dumps(manifest))
    assert cli.main(["eval", "--config", str(cfg), "--out-dir", str(out), "--quiet", "--resume"]) == 2
    assert "arms[0].steam.config.max_rerouted: stored 32, requested 'auto'" in capsys.readouterr().err
    assert calls == ["s"] and json.loads((out / "s.json").read_text()) == recs


SWEEP = ["sweep", "--generator", "random", "--size", "8", "--num-maps", "3", "--agents", "2", "--max-steps", "8",
         "--chunk-size", "1", "--action-mode", "sample", "--alpha", "0,2", "--gamma-time", "4", "--no-spatial",
         "--no-temporal", "--quiet"]


def test_an_interrupted_sweep_resumes_to_the_uninterrupted_result(tmp_path, capsys, monkeypatch):
    """A sweep keeps its finished chunks in DIR/sweep_results.json.partial (``resumable.PartialRun``,
    keyed on the plan's record): a rerun needs --resume, another grid is refused naming it, and the
    resumed records equal an uninterrupted sweep's."""
    straight = tmp_path / "straight"
    assert cli.main([*SWEEP, "--out-dir", str(straight)]) == 0
    want = json.loads((straight / "sweep_results.json").read_text())
    assert len(want) == 6 and not resumable.partial_path(straight / "sweep_results.json").exists()

    out = tmp_path / "sw"
    add = resumable.PartialRun.add

    def add_then_die(self, alias, new):  # the process is killed right after its second chunk is kept
        add(self, alias, new)
        if self.num_done == 4:
            raise KeyboardInterrupt("killed")

    monkeypatch.setattr(resumable.PartialRun, "add", add_then_die)
    with pytest.raises(KeyboardInterrupt):
        cli.main([*SWEEP, "--out-dir", str(out)])
    monkeypatch.setattr(resumable.PartialRun, "add", add)
    part = resumable.partial_path(out / "sweep_results.json")
    stored = json.loads(part.read_text())
    assert not (out / "sweep_results.json").exists() and stored["config"]["arms"][0]["sweep"] == {
        "alpha": [0.0, 2.0], "gamma_time": [4.0]}
    assert cli.main([*SWEEP, "--out-dir", str(out)]) == 2
    assert "pass --resume" in capsys.readouterr().err
    other = [a if a != "0,2" else "0,3" for a in SWEEP]
    assert cli.main([*other, "--out-dir", str(out), "--resume"]) == 2
    assert "arms[0].sweep.alpha: stored [0.0, 2.0], requested [0.0, 3.0]" in capsys.readouterr().err
    assert cli.main([*SWEEP, "--resume"]) == 2
    assert "--resume needs --out-dir" in capsys.readouterr().err
    assert json.loads(part.read_text()) == stored  # refusals leave the partial file alone

    assert cli.main([*SWEEP, "--out-dir", str(out), "--resume"]) == 0
    assert "resuming: 4 finished episode records" in capsys.readouterr().out
    resumed = json.loads((out / "sweep_results.json").read_text())
    assert not part.exists() and _strip(resumed) == _strip(want)
    kept = {(li, k): rec for li, k, rec in stored["arms"]["greedy-STEAM"]}
    assert len(kept) == 4 and all(rec in resumed for rec in kept.values())  # kept, not rerun (same runtimes)
    assert sorted(p.name for p in out.iterdir()) == ["sweep_heatmap.png", "sweep_results.json", "sweep_summary.json"]
