"""experiments/device/gpu_train.py (the prepared GPU-run script) at toy size on the CPU: data in a
background process beside training, the trained policy exported, the evaluation grid written."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO, load_experiment  # REPO: the repository root



@pytest.mark.slow
def test_gpu_train_script_tiny(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, str(REPO / "experiments" / "device" / "gpu_train.py"), "--tiny", "--out", str(out)]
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


def test_task_bundle_carries_the_benchmark_cells_to_a_machine_without_pogema(tmp_path, tiny_checkpoint, monkeypatch):
    """--make-task-bundle here, then the device side: every cell read (and checked) before any work,
    and the grid run on the bundle's tasks with pogema out of reach."""
    g = load_experiment("device/gpu_train.py", "gpu_train")
    from steam_jax import evaluation

    bundle = tmp_path / "cells.npz"
    assert g.main(["--tiny", "--make-task-bundle", str(bundle)]) == 0
    a = g._args(["--tiny", "--out", str(tmp_path / "run"), "--task-bundle", str(bundle)])
    tasks = g._bundle_tasks(a)
    assert set(tasks) == {f"{s}-{n}" for s, n in g.TINY_CELLS}
    for s, n in g.TINY_CELLS:
        ref = [evaluation.task_for_spec(sp, g._env_config(a)) for sp in g._cell_specs(a, s, n)]
        for t, r in zip(tasks[f"{s}-{n}"], ref):
            np.testing.assert_array_equal(t.starts, r.starts)
            np.testing.assert_array_equal(t.goals, r.goals)
    evaluation.save_task_bundle(tmp_path / "part.npz", g._cell_specs(a, *g.TINY_CELLS[0]), g._env_config(a))

    def no_pogema(*args, **kw):
        raise AssertionError("pogema was asked for a task")

    monkeypatch.setattr(evaluation, "task_for_spec", no_pogema)
    grid = g._eval_grid(a, tiny_checkpoint, tmp_path / "eval.json", "benchmark", tasks)
    assert {k for k in grid if not k.startswith("_")} == set(tasks)
    assert all(grid[k]["episodes"] == 1 for k in tasks)
    # a bundle without one of the cells is refused before any data is made or any model trained
    with pytest.raises(ValueError, match="has no task for map"):
        g.main(["--tiny", "--out", str(tmp_path / "run2"), "--task-bundle", str(tmp_path / "part.npz")])
    assert not (tmp_path / "run2").exists()
    # asking for the benchmark's tasks without pogema and without a bundle stops at once, too
    monkeypatch.setitem(sys.modules, "pogema", None)  # import pogema now raises ImportError
    with pytest.raises(SystemExit, match="needs pogema or --task-bundle"):
        g.main(["--tiny", "--out", str(tmp_path / "run3"), "--eval-source", "benchmark"])
    assert not (tmp_path / "run3").exists()
