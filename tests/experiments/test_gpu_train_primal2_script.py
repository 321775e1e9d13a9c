"""experiments/device/gpu_train_primal2.py (the prepared PRIMAL2 GPU-run script) at toy size on the CPU:
the CPU dataset copied in and continued by a background data process, a warm start from the shipped
checkpoint, the dense-maze cells alone and +STEAM written, and a rerun that resumes everything."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import REPO, load_experiment  # REPO: the repository root



@pytest.mark.slow
def test_gpu_train_primal2_script_tiny(tmp_path):
    from steam_jax.train import primal2_data as pd
    from steam_jax.train import primal2_trainer as tr

    g = load_experiment("device/gpu_train_primal2.py", "gpu_train_primal2")

    seed = tmp_path / "cpu_data"  # stands for the CPU run's dataset: same config, one shard
    pd.generate_dataset(seed, pd.Primal2DataConfig(**g.TINY_DATA), budget=1, max_shards=1, progress=False)
    seed_files = sorted(p.name for p in seed.glob("shard_*.npz"))
    out = tmp_path / "run"
    cmd = [sys.executable, str(REPO / "experiments" / "device" / "gpu_train_primal2.py"), "--tiny", "--out", str(out),
           "--init-data", str(seed)]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["train"]["step"] == 2 and s["init_from"].endswith("primal2-cpu.msgpack") and not s["resumed"]
    assert s["init_data"] == str(seed) and s["train_samples_available"] >= 100 and s["val_samples"] >= 30
    # the copied shards are the seed's, byte for byte, and the generator continued after them
    for f in seed_files:
        assert (out / "data_train" / f).read_bytes() == (seed / f).read_bytes()
    assert len(list((out / "data_train").glob("shard_*.npz"))) > len(seed_files)
    assert tr.load_train_state(out / "train" / tr.STATE_FILE)[6]["init_from"] == s["init_from"]
    assert set(s["eval"]) == {"dense_mazes-4 primal2", "dense_mazes-4 primal2+STEAM"}
    assert all(v["episodes"] == 1 and 0 <= v["CSR"][0] <= v["ISR"][0] <= 1 for v in s["eval"].values())
    assert not list((out / "data_train").glob(".*.tmp"))  # the data process left no partial shard
    # rerunning resumes: the trainer is at its last step, the cells are kept, nothing is retrained
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    s2 = json.loads((out / "summary.json").read_text())
    assert s2["resumed"] and s2["train"]["step"] == 2 and s2["eval"] == s["eval"]
    assert not list(out.glob("eval.*.json"))  # the cells of the same policy were kept, not set aside


def test_gpu_train_primal2_script_bad_arguments(tmp_path):
    g = load_experiment("device/gpu_train_primal2.py", "gpu_train_primal2")

    with pytest.raises(SystemExit):
        g._args(["--out", str(tmp_path), "--init-data", str(tmp_path / "missing")])
    with pytest.raises(SystemExit):
        g._args(["--out", str(tmp_path), "--init-from", str(tmp_path / "missing.msgpack")])
    with pytest.raises(SystemExit):
        g._args(["--out", str(tmp_path), "--workers", "1"])
    assert g._args(["--out", str(tmp_path), "--init-from", "none"]).init_from is None
