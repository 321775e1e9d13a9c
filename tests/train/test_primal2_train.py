"""PRIMAL2 imitation pipeline: data shards (round trip, resumable, validated) and the trainer (exact
resume, bad inputs). Tiny shapes: 11x11 mazes, 4-8 agents, chunks of 4 steps."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import env as env_lib
from steam_jax.train import primal2_data as pd
from steam_jax.train import primal2_trainer as tr
from steam_jax.types import MOVES_NP, Task

TINY = dict(episodes_per_shard=2, world_min=10, world_max=10, density_min=0.2, density_max=0.5, walls_min=2,
            walls_max=4, warehouse_fraction=0.0, agents=(4, 6), max_agent_fraction=0.3, refine_iters=5,
            time_limit=10.0, pad_to=11)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("p2data")
    cfg = pd.Primal2DataConfig(**TINY)
    m = pd.generate_dataset(d, cfg, budget=1, max_shards=2, progress=False)  # budget 1: one shard
    return d, cfg, m


# ----------------------------------------------------------------------------- data


def test_shard_round_trip_replays_to_the_goals(dataset):
    d, cfg, m = dataset
    assert m["format"] == pd.FORMAT and len(m["shards"]) == 1 and m["num_episodes"] >= 1
    eps = pd.load_episodes(d)
    assert len(eps) == m["num_episodes"] and eps.num_samples == m["num_samples"]
    stats = pd.read_shard_stats(d / m["shards"][0]["file"])
    for e in range(len(eps)):
        ep = eps.episode(e)
        meta = stats["episode_meta"][e]
        # the stored instance is exactly episode_instance's (same seeds -> same map, starts, goals)
        _, obst, starts, goals = pd.episode_instance(cfg, meta["episode"])
        h, w = ep["map_shape"]
        np.testing.assert_array_equal(ep["obstacles"][:h, :w], obst)
        assert ep["obstacles"][h:].all() and ep["obstacles"][:, w:].all()  # obstacle padding
        np.testing.assert_array_equal(ep["starts"], starts)
        np.testing.assert_array_equal(ep["goals"], goals)
        assert ep["actions"].shape == (meta["makespan"], meta["num_agents"])
        assert ep["labels"] is ep["actions"]  # expert data: labels are the executed actions
        # replaying the stored actions in the env moves every agent as planned and ends on the goals
        task = Task(jnp.asarray(ep["obstacles"]), jnp.asarray(starts), jnp.asarray(goals[:, None]),
                    jnp.asarray(ep["map_shape"]))
        cfg_env = env_lib.EnvConfig(max_episode_steps=1000)
        _, traj = env_lib.scan_actions(cfg_env, task, jnp.asarray(ep["actions"], jnp.int32))
        assert not np.asarray(traj["blocked"]).any()
        expect = starts + np.cumsum(MOVES_NP[ep["actions"]], axis=0)
        np.testing.assert_array_equal(np.asarray(traj["positions"]), expect)
        np.testing.assert_array_equal(expect[-1], goals)
        from steam_jax.experts import plan_costs

        assert plan_costs(np.concatenate([starts[None], expect]), goals) == (meta["soc"], meta["makespan"])


def test_generation_resumes_and_refuses_another_config(dataset, tmp_path):
    d, cfg, m = dataset
    shard = d / m["shards"][0]["file"]
    before = shard.read_bytes()
    m2 = pd.generate_dataset(d, cfg, budget=m["num_samples"] + 1, max_shards=2, progress=False)
    assert len(m2["shards"]) == 2 and shard.read_bytes() == before  # kept, not rebuilt
    assert m2["num_samples"] == m["num_samples"] + m2["shards"][1]["num_samples"]
    other = pd.Primal2DataConfig(**{**TINY, "refine_iters": 0})
    with pytest.raises(ValueError, match="another config.*refine_iters"):
        pd.generate_dataset(d, other, budget=10, progress=False)
    with pytest.raises(ValueError, match="no manifest"):
        pd.load_episodes(tmp_path)


def test_a_dataset_written_with_the_older_count_key_still_loads_and_resumes(dataset, tmp_path):
    """PRIMAL2 datasets written before the shared shard layer count a shard's agent-steps as
    ``samples`` (manifest entries and shard stats): they read back as ``num_samples``."""
    import shutil

    d, cfg, _ = dataset
    m = pd.read_manifest(d)  # as it is now (another test may have added a shard)
    old = tmp_path / "old"
    shutil.copytree(d, old)
    name = m["shards"][0]["file"]
    with np.load(old / name) as z:
        arrays = {k: z[k] for k in z.files}
    stats = json.loads(str(arrays.pop("stats")))
    stats["samples"] = stats.pop("num_samples")
    np.savez_compressed(old / name, stats=np.asarray(json.dumps(stats)), **arrays)
    man = json.loads((old / "manifest.json").read_text())
    for e in man["shards"]:
        e["samples"] = e.pop("num_samples")
    (old / "manifest.json").write_text(json.dumps(man))
    assert "num_samples" not in (old / "manifest.json").read_text().split('"shards"')[1]
    got = pd.read_manifest(old)
    assert [e["num_samples"] for e in got["shards"]] == [e["num_samples"] for e in m["shards"]]
    assert pd.read_shard_stats(old / name)["num_samples"] == m["shards"][0]["num_samples"]
    assert pd.load_episodes(old).num_samples == m["num_samples"]
    # resuming the generation reads the old stats (budget reached: nothing new) and rewrites the manifest
    again = pd.generate_dataset(old, cfg, budget=m["num_samples"], max_shards=len(m["shards"]), progress=False)
    assert again["num_samples"] == m["num_samples"] and again["shards"] == m["shards"]
    assert json.loads((old / "manifest.json").read_text())["shards"] == m["shards"]


def test_episode_instances_are_deterministic_and_fit():
    cfg = pd.Primal2DataConfig(warehouse_fraction=0.5)
    kinds = set()
    for j in range(12):
        a, b = pd.episode_instance(cfg, j), pd.episode_instance(cfg, j)
        assert a[0] == b[0]
        if a[1] is None:
            continue
        kinds.add(a[0]["kind"])
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_array_equal(a[2], b[2])
        n = a[2].shape[0]
        assert n in cfg.agents and n <= cfg.max_agent_fraction * (~a[1]).sum()
        assert max(a[1].shape) <= cfg.pad_to
        if a[0]["kind"] == "maze":
            assert a[1].shape == (2 * (a[0]["world"] // 2) + 1,) * 2
    assert kinds == {"maze", "warehouse"}


def test_warehouse_sampler_bound():
    from steam_jax import maps

    big = maps.parse_map(maps.warehouse_map(shelf_rows=6, shelves_per_row=3, shelf_width=8, shelf_gap=2,
                                            aisle_height=2, start_columns=2, start_width=2))
    assert max(big.obstacles.shape) == pd.WAREHOUSE_MAX_SIDE


@pytest.mark.parametrize("kwargs, match", [
    ({"world_min": 20, "world_max": 10}, "world_min"),
    ({"density_max": 1.5}, "density"),
    ({"agents": ()}, "agents"),
    ({"max_agent_fraction": 0.9}, "max_agent_fraction"),
    ({"pad_to": 30}, "pad_to"),
    ({"refine_iters": -1}, "refine_iters"),
    ({"warehouse_fraction": 2.0}, "warehouse_fraction"),
])
def test_bad_data_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        pd.Primal2DataConfig(**kwargs)


def test_pack_episodes_rejects_bad_episodes():
    o = np.zeros((4, 4), bool)
    ok = {"obstacles": o, "starts": np.zeros((2, 2)), "goals": np.ones((2, 2)), "actions": np.zeros((3, 2))}
    with pytest.raises(ValueError, match="outside 0..4"):
        pd.pack_episodes([{**ok, "actions": np.full((3, 2), 7)}], 4)
    with pytest.raises(ValueError, match="expected"):
        pd.pack_episodes([{**ok, "actions": np.zeros((3, 5))}], 4)
    with pytest.raises(ValueError, match="labels"):
        pd.pack_episodes([ok, {**ok, "labels": np.zeros((3, 2))}], 4)
    with pytest.raises(ValueError, match="pad"):
        pd.pack_episodes([ok], 3)
    packed = pd.pack_episodes([ok, {**ok, "actions": np.ones((5, 2))}], 6)
    assert packed["action_offsets"].tolist() == [0, 6, 16] and packed["obstacles"].shape == (2, 6, 6)


# ----------------------------------------------------------------------------- trainer

TRAIN = dict(lanes=((4, 1), (6, 1)), chunk_len=4, lr=1e-3, warmup_steps=2, val_every_s=0, ckpt_every_s=1e9)


def _lanes_for(dataset):
    eps = pd.load_episodes(dataset[0])
    counts = sorted(set(eps.num_agents.tolist()))
    return tuple((n, 1) for n in counts)


def test_resumed_training_equals_uninterrupted(dataset, tmp_path):
    d = dataset[0]
    cfg = tr.Primal2TrainConfig(**{**TRAIN, "lanes": _lanes_for(dataset), "max_steps": 3})
    full = tr.train(cfg, d, tmp_path / "full", progress=False, plot=False)
    part = tr.train(cfg, d, tmp_path / "part", stop_step=2, progress=False, plot=False)
    assert part["step"] == 2
    res = tr.train(cfg, d, tmp_path / "part", resume=True, progress=False, plot=False)
    assert res["step"] == 3 and res["samples"] == full["samples"]
    a = tr.load_train_state(tmp_path / "full" / tr.STATE_FILE)
    b = tr.load_train_state(tmp_path / "part" / tr.STATE_FILE)
    for x, y in zip(jax.tree_util.tree_leaves(a[1]), jax.tree_util.tree_leaves(b[1])):  # params, bit for bit
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for x, y in zip(jax.tree_util.tree_leaves(a[2]), jax.tree_util.tree_leaves(b[2])):  # optimiser state
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert a[4] == b[4]  # data cursor
    rows = [json.loads(line) for line in (tmp_path / "part" / tr.LOG_FILE).read_text().splitlines()]
    rows_full = [json.loads(line) for line in (tmp_path / "full" / tr.LOG_FILE).read_text().splitlines()]
    assert [r["loss"] for r in rows] == [r["loss"] for r in rows_full]
    assert all(np.isfinite(r["loss"]) for r in rows)
    # the exported policy checkpoint loads as PRIMAL2 params
    from steam_jax.policies.primal2.checkpoint import load_checkpoint

    p = load_checkpoint(tmp_path / "full" / tr.POLICY_FILE)
    np.testing.assert_array_equal(jax.tree_util.tree_leaves(p)[0], np.asarray(jax.tree_util.tree_leaves(a[1])[0]))
    # resuming with another trajectory-relevant setting is refused, naming it
    with pytest.raises(tr.CheckpointMismatchError, match="lr"):
        tr.train(tr.Primal2TrainConfig(**{**TRAIN, "lanes": cfg.lanes, "max_steps": 3, "lr": 5e-4}), d,
                 tmp_path / "part", resume=True, progress=False, plot=False)
    with pytest.raises(ValueError, match="exists"):
        tr.train(cfg, d, tmp_path / "full", progress=False, plot=False)


def test_init_from_equals_a_fresh_run_from_those_params(dataset, tmp_path):
    """A warm start (init_from) is a new run from the given params: the same trajectory as a fresh run
    whose initial params are those (here: param_seed 7), with its own lanes, step 0 and a fresh optimiser."""
    from steam_jax.policies.primal2.checkpoint import load_checkpoint, save_checkpoint
    from steam_jax.policies.primal2.network import init_params

    d = dataset[0]
    src = save_checkpoint(tmp_path / "src.msgpack", jax.device_get(init_params(jax.random.PRNGKey(7))))
    cfg = tr.Primal2TrainConfig(**{**TRAIN, "lanes": _lanes_for(dataset), "max_steps": 1})
    zero = tr.train(cfg, d, tmp_path / "zero", init_from=src, stop_step=0, progress=False, plot=False)
    assert zero["step"] == 0
    for x, y in zip(jax.tree_util.tree_leaves(load_checkpoint(src)),
                    jax.tree_util.tree_leaves(load_checkpoint(tmp_path / "zero" / tr.POLICY_FILE))):
        np.testing.assert_array_equal(x, y)
    warm = tr.train(cfg, d, tmp_path / "warm", init_from=src, progress=False, plot=False)
    fresh = tr.train(tr.Primal2TrainConfig(**{**TRAIN, "lanes": cfg.lanes, "max_steps": 1, "param_seed": 7}), d,
                     tmp_path / "fresh", progress=False, plot=False)
    assert warm["step"] == fresh["step"] == 1 and warm["samples"] == fresh["samples"] > 0
    a = tr.load_train_state(tmp_path / "warm" / tr.STATE_FILE)
    b = tr.load_train_state(tmp_path / "fresh" / tr.STATE_FILE)
    for x, y in zip(jax.tree_util.tree_leaves(a[1]), jax.tree_util.tree_leaves(b[1])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert a[6]["init_from"] == str(src)  # recorded, and kept across a resume
    before = (tmp_path / "warm" / tr.POLICY_FILE).read_bytes()
    assert tr.train(cfg, d, tmp_path / "warm", resume=True, progress=False, plot=False)["step"] == 1
    assert (tmp_path / "warm" / tr.POLICY_FILE).read_bytes() == before  # no step taken: nothing rewritten
    assert tr.load_train_state(tmp_path / "warm" / tr.STATE_FILE)[6]["init_from"] == str(src)
    with pytest.raises(ValueError, match="init_from starts a new run"):
        tr.train(cfg, d, tmp_path / "warm", resume=True, init_from=src, progress=False, plot=False)
    (tmp_path / "junk.msgpack").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.msgpack"):
        tr.train(cfg, d, tmp_path / "junk_run", init_from=tmp_path / "junk.msgpack", progress=False, plot=False)
    assert not (tmp_path / "junk_run" / tr.STATE_FILE).exists()


def test_finish_replay_masks_agents_after_their_first_arrival(dataset):
    """In 'finish' replay an agent has samples up to and including the step onto its goal (its first
    arrival) and none after; in 'nothing' replay every agent has a sample at every plan step."""
    eps = pd.load_episodes(dataset[0])
    ep = eps.episode(0)
    t_len, n = ep["actions"].shape
    paths = ep["starts"] + np.concatenate([np.zeros((1, n, 2), int), np.cumsum(MOVES_NP[ep["actions"]], 0)])
    on = np.all(paths == ep["goals"][None], -1)  # (T + 1, N)
    first = np.argmax(on, axis=0)  # first time on the goal (0 = starts there: impossible here)
    want = np.arange(t_len)[:, None] < first[None, :]  # active before step t
    for mode, expect in (("finish", want), ("nothing", np.ones_like(want))):
        lane = jax.tree_util.tree_map(lambda x: x[None], tr.lane_init(ep, mode))
        a = jnp.asarray(ep["actions"][None], jnp.int32)
        _, _, _, _, mask, _, _ = jax.jit(tr._sequences, static_argnums=0)(
            mode, (lane,), (a,), (a,), (jnp.ones((1, t_len), bool),))
        np.testing.assert_array_equal(np.asarray(mask).reshape(n, t_len).T, expect)


def test_interaction_steps_and_their_loss_weight(dataset):
    """An interaction step is one whose label does not lower the agent's unit cost-to-go along the
    replayed plan (J(p_{t+1}) >= J(p_t) when the label is the move made); with interaction_weight w the
    train loss is sum(v * nll) / sum(v), v = w there and 1 elsewhere, and w = 1 is the plain mean."""
    from steam_jax import cost2go

    eps = pd.load_episodes(dataset[0])
    ep = eps.episode(0)
    t_len, n = ep["actions"].shape
    paths = ep["starts"] + np.concatenate([np.zeros((1, n, 2), int), np.cumsum(MOVES_NP[ep["actions"]], 0)])
    j = np.asarray(cost2go.distance_fields(jnp.asarray(ep["obstacles"]), jnp.asarray(ep["goals"], jnp.int32)))
    jp = j[np.arange(n)[None, :], paths[..., 0], paths[..., 1]]  # (T + 1, N)
    want = jp[1:] >= jp[:-1]
    lane = jax.tree_util.tree_map(lambda x: x[None], tr.lane_init(ep, "nothing"))
    a = jnp.asarray(ep["actions"][None], jnp.int32)
    seq = jax.jit(tr._sequences, static_argnums=0)("nothing", (lane,), (a,), (a,), (jnp.ones((1, t_len), bool),))
    _, maps, vecs, labs, mask, carry0, inter = seq
    np.testing.assert_array_equal(np.asarray(inter).reshape(n, t_len).T, want)
    assert 0 < want.sum() < want.size  # the plan both waits or yields and makes progress

    from steam_jax.policies.primal2.network import init_params

    params = init_params(jax.random.PRNGKey(0))
    nll = np.asarray(tr._nll("float32", params, maps, vecs, labs, mask, carry0)[0], np.float64)
    m, it = np.asarray(mask), np.asarray(inter) & np.asarray(mask)
    for w in (1.0, 3.0):
        cfg = tr.Primal2TrainConfig(**{**TRAIN, "lanes": ((n, 1),), "chunk_len": t_len, "interaction_weight": w,
                                       "replay_on_target": "nothing"})
        opt_state = tr.make_optimizer(cfg).init(params)
        fresh = jax.tree_util.tree_map(jnp.array, (params, lane))  # the step donates both
        *_, metrics = tr.make_train_step(cfg)(fresh[0], opt_state, (fresh[1],), (a,), (a,), (jnp.ones((1, t_len), bool),))
        v = np.where(it, w, 1.0) * m
        np.testing.assert_allclose(float(metrics["loss"]), (v * nll).sum() / v.sum(), rtol=1e-5)
        assert float(metrics["inter"]) == pytest.approx(it.sum() / m.sum())


def test_validation_rows(dataset, tmp_path):
    """Closed-loop validation (a jitted batch rollout of the policy) and the teacher-forced loss on a
    held-out set are logged at step 0 with sane values."""
    cfg = tr.Primal2TrainConfig(**{**TRAIN, "lanes": _lanes_for(dataset), "max_steps": 1, "val_every_s": 1e9,
                                   "val_episodes": 2, "val_agents": 3, "val_world": 8, "val_max_steps": 5})
    tr.train(cfg, dataset[0], tmp_path / "v", val_dir=dataset[0], progress=False, plot=True)
    rows = [json.loads(line) for line in (tmp_path / "v" / tr.LOG_FILE).read_text().splitlines()]
    val = [r for r in rows if r["kind"] == "val"]
    assert len(val) == 1 and val[0]["step"] == 0
    v = val[0]
    assert 0.0 <= v["val_CSR"] <= v["val_ISR"] <= 1.0 and np.isfinite(v["val_loss"]) and 0 <= v["val_acc"] <= 1
    assert v["val_samples"] > 0 and v["cpu_s"] > 0
    assert (tmp_path / "v" / "curve.png").is_file()
    t = tr.validation_tasks(cfg)
    assert t.starts.shape == (2, 3, 2) and t.obstacles.shape[1:] == (11, 11)  # world 8: side 2 * 4 + 3


def test_lanes_need_matching_episodes(dataset, tmp_path):
    cfg = tr.Primal2TrainConfig(**{**TRAIN, "lanes": ((5, 1),)})
    with pytest.raises(ValueError, match="no episode with 5 agents"):
        tr.train(cfg, dataset[0], tmp_path / "x", progress=False, plot=False)


@pytest.mark.parametrize("kwargs, match", [
    ({"lanes": ((4, 0),)}, "lanes"),
    ({"lanes": ((4, 1), (4, 2))}, "once"),
    ({"chunk_len": 0}, "chunk_len"),
    ({"optimizer": "sgd"}, "optimizer"),
    ({"lr": 0.0}, "lr"),
    ({"dtype": "float16"}, "dtype"),
    ({"val_on_target": "restart"}, "val_on_target"),
    ({"replay_on_target": "restart"}, "replay_on_target"),
])
def test_bad_train_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tr.Primal2TrainConfig(**kwargs)


def test_cli_lanes_parser():
    import argparse

    from steam_jax.train.cli import parse_lanes

    assert parse_lanes("8x2,16x1") == ((8, 2), (16, 1))
    with pytest.raises(argparse.ArgumentTypeError):
        parse_lanes("8-2")
