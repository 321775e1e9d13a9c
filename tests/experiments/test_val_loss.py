"""experiments/eval/val_loss.py: the batch-means CI by hand, the paired columns, agreement with the trainer's
validation loss, and bad arguments refused before any scoring."""

from __future__ import annotations

import json
import math
import shutil

import jax
import numpy as np
import pytest
from conftest import load_experiment, write_tiny_dataset

from steam_jax.policies.mapf_gpt import GPTConfig, init_params, save_checkpoint
from steam_jax.policies.mapf_gpt.checkpoint import load_checkpoint
from steam_jax.train import trainer as T


@pytest.fixture(scope="module")
def vl():
    return load_experiment("eval/val_loss.py", "val_loss")


def test_block_ci_is_batch_means_by_hand(vl):
    # blocks of 2: means 1.5, 3.5, 5.5 -> sd 2; the trailing 7 counts in the mean, not in the spread
    m, h = vl.block_ci(np.array([1, 2, 3, 4, 5, 6, 7.0]), 2)
    assert m == pytest.approx(4.0) and h == pytest.approx(1.96 * 2 / math.sqrt(3))
    assert vl.block_ci(np.array([1.0, 3.0]), 2) == (2.0, 0.0)  # one block: no spread
    with pytest.raises(ValueError, match="no values"):
        vl.block_ci(np.array([]), 2)


def test_rows_pair_sample_by_sample_and_match_the_trainer(vl, tiny_checkpoint, tmp_path):
    tok, lab = write_tiny_dataset(tmp_path / "val", n=40, seed=3)
    twin = shutil.copy(tiny_checkpoint, tmp_path / "twin.msgpack")
    cfg = GPTConfig(n_layer=2, n_head=2, n_embd=16)
    other = save_checkpoint(tmp_path / "other.msgpack", cfg, init_params(cfg, jax.random.PRNGKey(7)))
    out = tmp_path / "rows.json"
    # batch 16 over 40 samples: the last chunk (8) is smaller
    table = vl.main(["--val-dir", str(tmp_path / "val"), "--checkpoint", f"a={tiny_checkpoint}",
                     "--checkpoint", f"twin={twin}", "--checkpoint", f"b={other}", "--batch", "16",
                     "--block", "8", "--json", str(out)])
    a, twin_row, b = table
    assert a["samples"] == 40 and "dCE" not in a
    assert twin_row["dCE"] == (0.0, 0.0) and twin_row["dacc"] == (0.0, 0.0)
    assert b["dCE"][0] == pytest.approx(b["CE"] - a["CE"], abs=1e-12)
    assert b["dacc"][0] == pytest.approx(b["acc"] - a["acc"], abs=1e-12)
    # the same numbers as the trainer's validation pass (other chunking, same model)
    tc = T.TrainConfig(n_layer=2, n_head=2, n_embd=16, dtype="float32", eval_batch=12)
    ref = T.evaluate_loss(tc, load_checkpoint(other)[1], tok, lab)
    assert b["CE"] == pytest.approx(ref["val_loss"], rel=1e-6) and b["acc"] == pytest.approx(ref["val_acc"])
    doc = json.loads(out.read_text())
    assert doc["format"] == vl.FORMAT and [r["name"] for r in doc["rows"]] == ["a", "twin", "b"]
    assert "| b | 40 |" in vl.render(table, 8)


def test_bad_arguments_are_refused_before_scoring(vl, tiny_checkpoint, tmp_path):
    val = str(tmp_path / "none")  # never read: every refusal comes first
    with pytest.raises(ValueError, match="NAME=PATH"):
        vl.main(["--val-dir", val, "--checkpoint", str(tiny_checkpoint)])
    with pytest.raises(FileNotFoundError, match="no file"):
        vl.main(["--val-dir", val, "--checkpoint", f"a={tmp_path / 'missing.msgpack'}"])
    with pytest.raises(ValueError, match="repeat"):
        vl.main(["--val-dir", val, "--checkpoint", f"a={tiny_checkpoint}", "--checkpoint", f"a={tiny_checkpoint}"])
    with pytest.raises(ValueError, match="--block"):
        vl.main(["--val-dir", val, "--checkpoint", f"a={tiny_checkpoint}", "--block", "0"])
