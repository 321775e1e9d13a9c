"""The train states shipped in checkpoints/ load into the training core as they were written (configs,
step, cursor, params read back exactly) and continue: one more optimiser step from their params and
optimiser state."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
from conftest import REPO, write_tiny_dataset
from flax import serialization

from steam_jax.train import primal2_data as pd
from steam_jax.train import shards
from steam_jax.train import primal2_trainer as tr
from steam_jax.train import trainer as T

GPT_STATE = REPO / "checkpoints" / "mapf-gpt-2l64-cpu.train_state.msgpack"
PRIMAL2_STATE = REPO / "checkpoints" / "primal2-cpu.train_state.msgpack"


def _raw(path):
    return serialization.msgpack_restore(path.read_bytes())


def _same_leaves(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _adam_count(opt_state):
    counts = [int(x) for p, x in jax.tree_util.tree_leaves_with_path(opt_state) if "count" in jax.tree_util.keystr(p)]
    assert counts and len(set(counts)) == 1, counts
    return counts[0]


def test_shipped_mapf_gpt_train_state_loads_and_resumes(tmp_path):
    raw = _raw(GPT_STATE)
    cfg, params, opt_state, step, cursor, extra = T.load_train_state(GPT_STATE)
    assert cfg.to_dict() == raw["train_config"] and step == raw["step"] == 12_000
    assert cursor == {"epoch": int(raw["cursor"]["epoch"]), "index": int(raw["cursor"]["index"]),
                      "shards": list(raw["cursor"]["shards"])}
    assert extra == json.loads(raw["extra"]) and extra["samples"] == 768_000
    _same_leaves(params, raw["params"])
    assert _adam_count(opt_state) == step
    # continue one step through trainer.train: the cursor reset to a dataset here (as a DDG round does)
    write_tiny_dataset(tmp_path / "data", n=2 * cfg.batch_size)
    start = T.save_train_state(tmp_path / "start.msgpack", cfg, params, opt_state, step=step,
                               cursor={"epoch": 0, "index": 0, "shards": ["shard_00000.npz"]}, extra=extra)
    longer = dataclasses.replace(cfg, max_iters=cfg.max_iters + 1)
    out = T.train(longer, tmp_path / "data", tmp_path / "run", resume_from=start, allow_changes=("max_iters",),
                  progress=False, plot=False)
    assert out["step"] == step + 1 and out["samples"] == extra["samples"] + cfg.batch_size
    _, p1, o1, s1, c1, _ = T.load_train_state(tmp_path / "run" / T.STATE_FILE)
    assert s1 == step + 1 and _adam_count(o1) == step + 1 and c1["index"] == cfg.batch_size
    moved = [float(jnp.abs(a - b).max()) for a, b in zip(jax.tree_util.tree_leaves(p1), jax.tree_util.tree_leaves(params))]
    assert all(np.isfinite(moved)) and 0 < max(moved) < 0.01  # one small step at the schedule's end


def test_shipped_primal2_train_state_loads_and_resumes(tmp_path):
    raw = _raw(PRIMAL2_STATE)
    cfg, params, opt_state, step, cursor, dynamic, extra = tr.load_train_state(PRIMAL2_STATE)
    # a field added since the state was written (interaction_weight) loads at its default, which is
    # what that run trained with
    stored = cfg.to_dict()
    assert {k: stored[k] for k in raw["train_config"]} == raw["train_config"] and step == raw["step"] == 1283
    assert set(stored) - set(raw["train_config"]) == {"interaction_weight"} and cfg.interaction_weight == 1.0
    assert cfg.lanes == ((8, 2), (16, 1), (32, 1), (64, 1)) and cursor == json.loads(raw["cursor"])
    assert sorted(dynamic) == ["0", "1", "2", "3"] and extra == json.loads(raw["extra"])
    _same_leaves(params, raw["params"])
    assert _adam_count(opt_state) == step
    # one more Nadam step from the stored params and optimiser state, on small lanes of a tiny dataset
    # (the optimiser state does not depend on the lanes; the stored cursor is the original dataset's)
    o = np.zeros((6, 6), bool)
    eps = [{"obstacles": o, "starts": np.array([[0, 0], [2, 5]]), "goals": np.array([[0, 3], [2, 2]]),
            "actions": np.array([[4, 3], [4, 3], [4, 3]])}]  # right / left, three steps each
    data = tmp_path / "data"
    pd.write_shard(data / "shard_00000.npz", eps, 6, {"shard": 0, "num_samples": 6, "episodes": 1, "skipped": 0,
                                                       "unsolved": 0, "invalid": 0})
    shards.manifest_from_stats(pd.KIND, data, pd.Primal2DataConfig(world_min=2, world_max=5, warehouse_fraction=0.0,
                                                                   pad_to=6), {0: pd.read_shard_stats(data / "shard_00000.npz")})
    small = dataclasses.replace(cfg, lanes=((2, 1),), chunk_len=4)
    lanes = tr._Lanes(data, small)
    p1, o1, groups, m = tr.make_train_step(small)(params, opt_state, *lanes.next())
    assert int(m["valid"]) == 6 and np.isfinite(float(m["loss"])) and _adam_count(o1) == step + 1
    lanes.update((groups,), dict(m))
    tr.save_train_state(tmp_path / "state.msgpack", small, p1, o1, step=step + 1, lanes=lanes, extra=extra)
    back = tr.load_train_state(tmp_path / "state.msgpack", small)
    assert back[3] == step + 1
    _same_leaves((back[1], back[2]), (p1, o1))
