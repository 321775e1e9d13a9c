"""experiments/device/steam_throughput.py (the prepared device benchmark of STEAM's throughput): its
arguments are checked before any work, its tasks are distinct generated ones, and at toy size on the
CPU it writes every arm with its ratio to the bare policy."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO, assert_refused, load_experiment  # REPO: the repository root

SCRIPT = REPO / "experiments" / "device" / "steam_throughput.py"


@pytest.fixture(scope="module")
def st():
    return load_experiment("device/steam_throughput.py", "steam_throughput")


@pytest.mark.parametrize("argv, message", [
    (["--arms", "greedy,astar"], "unknown arms"),
    (["--episodes", "10", "--chunk", "4"], "multiple of --chunk"),
    (["--agents", "0"], "--agents must be >= 1"),
    (["--chunk", "0"], "--chunk must be >= 1"),
])
def test_bad_arguments_stop_before_any_work(st, argv, message, capsys):
    assert_refused(st.parse_args, argv, message, capsys)


def test_tasks_are_distinct_generated_maps(st):
    tb = st.make_tasks(3, 12, 6, "maze")
    obst = np.asarray(tb.obstacles)
    assert obst.shape == (3, 12, 12) and len({o.tobytes() for o in obst}) == 3
    starts = np.asarray(tb.starts)
    assert all(len({tuple(c) for c in s}) == 6 for s in starts)  # distinct starts in every episode
    with pytest.raises(ValueError, match="could not place"):
        st.make_tasks(1, 4, 40, "random")


@pytest.mark.slow
def test_tiny_run_writes_every_arm(tmp_path):
    out = tmp_path / "tp.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--tiny", "--out", str(out)], cwd=REPO,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rec = json.loads(out.read_text())
    rows = {r["arm"]: r for r in rec["rows"]}
    assert list(rows) == ["greedy", "greedy + STEAM", "mapf-gpt-2M", "mapf-gpt-2M + STEAM"]
    for arm, bare in (("greedy + STEAM", "greedy"), ("mapf-gpt-2M + STEAM", "mapf-gpt-2M")):
        assert rows[arm]["vs_bare_policy"] == round(rows[arm]["wall_s"] / rows[bare]["wall_s"], 3)
    assert all(r["episodes"] == 2 and r["agent_steps_per_s"] > 0 for r in rows.values())
    assert rec["args"]["dtype"] == "float32" and "| greedy + STEAM | random |" in proc.stdout
