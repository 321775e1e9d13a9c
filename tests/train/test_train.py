"""Trainer: loss falls, schedule/decay mask, exact resume, bad checkpoints, CLI wiring (tiny model)."""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import write_tiny_dataset

from steam_jax.policies.mapf_gpt.checkpoint import load_checkpoint
from steam_jax.policies.mapf_gpt.model import init_params
from steam_jax.train import cli
from steam_jax.train import trainer as T

TINY = dict(n_layer=1, n_head=2, n_embd=16, batch_size=16, micro_batch=8, lr=3e-3, warmup_iters=1,
            max_iters=6, dtype="float32", eval_every=2, eval_samples=16, eval_batch=8, ckpt_every_s=1e9)


def test_loss_falls_on_fixed_batch():
    cfg = T.TrainConfig(**{**TINY, "max_iters": 20, "lr": 1e-2})
    rng = np.random.default_rng(1)
    tok = rng.integers(0, 67, (2, 8, 256)).astype(np.int8)
    lab = rng.integers(0, 5, (2, 8)).astype(np.int8)
    params = init_params(cfg.model_config(), jax.random.PRNGKey(0))
    opt_state = T.make_optimizer(cfg).init(params)
    step = T.make_train_step(cfg)
    losses = []
    for _ in range(10):
        params, opt_state, m = step(params, opt_state, jnp.asarray(tok), jnp.asarray(lab))
        losses.append(float(m["loss"]))
    # starts near log(67) (full-vocabulary CE) and falls
    assert abs(losses[0] - np.log(67)) < 0.3
    assert losses[-1] < losses[0] - 1.0


def test_schedule_and_decay_mask():
    cfg = T.TrainConfig(**{**TINY, "warmup_iters": 4, "max_iters": 20, "lr": 1e-3})
    s = T.lr_schedule(cfg)
    assert float(s(0)) == 0.0
    assert float(s(2)) == pytest.approx(5e-4)
    assert float(s(4)) == pytest.approx(1e-3)
    assert float(s(20)) == pytest.approx(1e-4)  # cosine ends at lr / 10
    # zero gradients after warmup: only rank>=2 params shrink (decoupled weight decay)
    params = init_params(cfg.model_config(), jax.random.PRNGKey(0))
    opt = T.make_optimizer(cfg)
    st = opt.init(params)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    for _ in range(5):
        upd, st = opt.update(zeros, st, params)
    flat = jax.tree_util.tree_leaves_with_path(upd)
    for path, u in flat:
        name = jax.tree_util.keystr(path)
        if u.ndim >= 2:
            assert float(jnp.abs(u).max()) > 0, name
        else:
            assert float(jnp.abs(u).max()) == 0, name  # LayerNorm scales: no decay


def test_grad_accumulation_equals_full_batch():
    cfg_a = T.TrainConfig(**{**TINY, "batch_size": 16, "micro_batch": 8})
    cfg_b = T.TrainConfig(**{**TINY, "batch_size": 16, "micro_batch": 16})
    rng = np.random.default_rng(2)
    tok = rng.integers(0, 67, (16, 256)).astype(np.int8)
    lab = rng.integers(0, 5, (16,)).astype(np.int8)
    p0 = init_params(cfg_a.model_config(), jax.random.PRNGKey(0))
    outs = []
    for cfg in (cfg_a, cfg_b):
        p = jax.tree_util.tree_map(jnp.array, p0)
        st = T.make_optimizer(cfg).init(p)
        a = cfg.accum_steps
        p, st, m = T.make_train_step(cfg)(p, st, jnp.asarray(tok.reshape(a, -1, 256)), jnp.asarray(lab.reshape(a, -1)))
        outs.append((p, float(m["loss"])))
    assert outs[0][1] == pytest.approx(outs[1][1], rel=1e-5)
    for x, y in zip(jax.tree_util.tree_leaves(outs[0][0]), jax.tree_util.tree_leaves(outs[1][0])):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    write_tiny_dataset(root / "data")
    write_tiny_dataset(root / "val", n=16, seed=5)
    cfg = T.TrainConfig(**TINY)
    straight = T.train(cfg, root / "data", root / "a", val_dir=root / "val", progress=False, plot=True)
    T.train(cfg, root / "data", root / "b", val_dir=root / "val", stop_step=3, progress=False, plot=False)
    resumed = T.train(cfg, root / "data", root / "b", val_dir=root / "val", resume=True, progress=False, plot=False)
    return root, cfg, straight, resumed


def test_resume_is_bit_identical(runs):
    root, cfg, straight, resumed = runs
    assert straight["step"] == resumed["step"] == cfg.max_iters
    _, pa, oa, sa, ca, _ = T.load_train_state(root / "a" / T.STATE_FILE)
    _, pb, ob, sb, cb, _ = T.load_train_state(root / "b" / T.STATE_FILE)
    assert sa == sb == 6 and ca == cb
    assert ca["epoch"] == 2  # 40 samples, batch 16: the run crossed epoch boundaries
    for x, y in zip(jax.tree_util.tree_leaves((pa, oa)), jax.tree_util.tree_leaves((pb, ob))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    rows = lambda d: [json.loads(line) for line in (root / d / "log.jsonl").read_text().splitlines()]
    la = {r["step"]: r["loss"] for r in rows("a") if r["kind"] == "train"}
    lb = {r["step"]: r["loss"] for r in rows("b") if r["kind"] == "train"}
    assert la == lb and sorted(la) == [1, 2, 3, 4, 5, 6]


def test_run_outputs(runs):
    root, cfg, straight, _ = runs
    assert (root / "a" / "loss.png").stat().st_size > 1000
    pcfg, params = load_checkpoint(root / "a" / T.POLICY_FILE)
    assert pcfg == cfg.model_config()
    val = [json.loads(line) for line in (root / "a" / "log.jsonl").read_text().splitlines() if '"val"' in line]
    assert [r["step"] for r in val] == [0, 2, 4, 6]
    assert all(0.0 <= r["val_acc"] <= 1.0 and r["val_loss"] > 0 for r in val)
    assert straight["val_loss"] == val[-1]["val_loss"]


def test_bad_checkpoints_stop_with_a_reason(runs, tmp_path):
    root, cfg, _, _ = runs
    good = root / "a" / T.STATE_FILE
    with pytest.raises(T.CheckpointMismatchError, match="n_embd: checkpoint 16 vs requested 32"):
        T.load_train_state(good, T.TrainConfig(**{**TINY, "n_embd": 32}))
    with pytest.raises(T.CheckpointMismatchError, match="lr: checkpoint"):
        T.train(T.TrainConfig(**{**TINY, "lr": 1e-2}), root / "data", root / "a", resume=True, progress=False)
    bad = tmp_path / T.STATE_FILE
    bad.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    with pytest.raises(T.CheckpointMismatchError, match="corrupt"):
        T.load_train_state(bad, cfg)
    with pytest.raises(T.CheckpointMismatchError, match="does not exist"):
        T.load_train_state(tmp_path / "nothing.msgpack")
    with pytest.raises(ValueError, match="exists: pass resume"):
        T.train(cfg, root / "data", root / "a", progress=False)
    # eval/checkpoint cadence may change on resume; the schedule only when asked for
    T.load_train_state(good, T.TrainConfig(**{**TINY, "eval_every": 7, "ckpt_every_s": 5.0}))
    longer = T.TrainConfig(**{**TINY, "max_iters": 10})
    with pytest.raises(T.CheckpointMismatchError, match="max_iters"):
        T.load_train_state(good, longer)
    got = T.load_train_state(good, longer, allow_changes=("max_iters",))
    assert got[0].max_iters == 10 and got[3] == 6
    with pytest.raises(T.CheckpointMismatchError, match="cannot change"):
        T.load_train_state(good, longer, allow_changes=("n_embd",))


def test_resume_from_elsewhere_continues(runs, tmp_path):
    root, cfg, _, _ = runs
    longer = T.TrainConfig(**{**TINY, "max_iters": 7})
    out = T.train(longer, root / "data", tmp_path / "c", resume_from=root / "a" / T.STATE_FILE,
                  allow_changes=("max_iters",), progress=False, plot=False)
    assert out["step"] == 7 and (tmp_path / "c" / T.STATE_FILE).is_file()
    assert (root / "a" / T.STATE_FILE).is_file()  # the source is left alone


def test_cli_parsers(tmp_path):
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    cli.add_data_parser(sub)
    cli.add_train_parser(sub)
    a = p.parse_args(["train", "--data", "d", "--out", "o", "--resume", "--n-embd", "64"])
    assert a.func is cli.cmd_train and a.resume
    assert cli._train_config(a).n_embd == 64
    a = p.parse_args(["train", "--data", "d", "--out", "o", "--model", "2M"])
    assert cli._train_config(a).model_config().num_params() == 1_589_440
    a = p.parse_args(["data", "--out", "x", "--budget", "10", "--map-seed-offset", "5"])
    assert a.func is cli.cmd_data
    assert cli.cmd_data(a) == 2  # seed offset inside the benchmark range is refused


@pytest.mark.parametrize("change, match", [
    ({"micro_batch": 0}, r"TrainConfig.micro_batch must be >= 1, got 0"),
    ({"batch_size": 12}, "multiple of micro_batch=8"),
    ({"dtype": "float16"}, r"TrainConfig.dtype must be one of \('bfloat16', 'float32'\)"),
    ({"warmup_iters": 6}, "warmup_iters < max_iters"),
    ({"log_every": 0}, "log_every"),
])
def test_bad_train_config(change, match):
    with pytest.raises(ValueError, match=match):
        T.TrainConfig(**{**TINY, **change})
