"""experiments/gpu_train.py (the prepared device-session script) at toy size on the CPU: data in a
background process beside training, the trained policy exported, the evaluation grid written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_gpu_train_script_tiny(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, str(REPO / "experiments" / "gpu_train.py"), "--tiny", "--out", str(out)]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["train"]["step"] == 3 and s["train_config"]["n_layer"] == 1
    assert s["train_samples_available"] >= 150 and s["val_samples"] >= 40
    assert set(s["eval"]) == {"random-4", "mazes-4"} and all(v["episodes"] == 1 for v in s["eval"].values())
    assert s["eval_source"] == "benchmark"  # pogema is installed here
    assert (out / "train" / "policy.msgpack").is_file()
    if "not exported" not in s["exported"]:
        torch = pytest.importorskip("torch")
        ck = torch.load(s["exported"], weights_only=True)
        assert ck["model_args"]["n_layer"] == 1 and "lm_head.weight" in ck["model"]
    # the background data process is gone (it was stopped or had finished) and left no partial shard
    assert not list((out / "data_train").glob(".*.tmp"))
    # rerunning resumes: the trainer is at its last step, the grid is complete, nothing is recomputed
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((out / "summary.json").read_text())["eval"] == s["eval"]
