"""On-policy recovery data for PRIMAL2 (steam_jax.train.primal2_recovery): episodes start where the
policy's rollout failed, the expert's plan from there reaches the goals in the env, and the union
dataset keeps the base shards' names. Tiny shapes: 11x11 mazes, 4 agents, 12-step rollouts."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import env as env_lib
from steam_jax import runner
from steam_jax import tasks as tasks_lib
from steam_jax.policies.primal2 import make_primal2_policy
from steam_jax.policies.primal2.checkpoint import save_checkpoint
from steam_jax.policies.primal2.network import init_params
from steam_jax.train import primal2_data as pd
from steam_jax.train import primal2_recovery as rc

TINY = dict(episodes_per_shard=2, world_min=10, world_max=10, density_min=0.2, density_max=0.5, walls_min=2,
            walls_max=4, warehouse_fraction=0.0, agents=(4,), max_agent_fraction=0.3, refine_iters=5,
            time_limit=10.0, pad_to=11)


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec")
    base_cfg = pd.Primal2DataConfig(**TINY)
    pd.generate_dataset(root / "base", base_cfg, budget=1, max_shards=1, progress=False)
    params = jax.device_get(init_params(jax.random.PRNGKey(3)))  # an untrained policy: it fails
    ckpt = save_checkpoint(root / "policy.msgpack", params)
    rcfg = rc.RecoveryConfig(data=dataclasses.replace(base_cfg, map_seed_offset=7), max_steps=12, window=4,
                             min_gain=0, dtype="float32", chunk=2)
    m = rc.generate_recovery_dataset(root / "union", ckpt, root / "base", rcfg, shards=1, progress=False)
    return root, base_cfg, rcfg, params, ckpt, m


def test_recovery_episodes_start_at_the_policys_failure_state(made):
    root, _, rcfg, params, _, m = made
    stats = pd.read_shard_stats(root / "union" / "recovery_00000.npz")
    kept = [r for r in stats["records"] if r.get("kept")]
    assert kept and stats["episodes"] == len(kept)
    eps = pd.load_episodes(root / "union", ["recovery_00000.npz"])
    policy = make_primal2_policy(params)
    env_cfg = env_lib.EnvConfig("soft", "finish", rcfg.max_steps)
    for e, rec in enumerate(kept):
        ep = eps.episode(e)
        _, obst, starts0, goals = pd.episode_instance(rcfg.data, rec["episode"])
        np.testing.assert_array_equal(ep["goals"], goals)
        # the policy's own rollout from the instance reaches exactly these starts at step t
        task = tasks_lib.batch_tasks([tasks_lib.make_task(obst, starts0, goals)], (11, 11))
        out = runner.batch_rollout(env_cfg, policy, policy.params, task, jax.random.PRNGKey(0)[None],
                                   action_mode="argmax", record=True)
        np.testing.assert_array_equal(np.asarray(out.positions)[0, rec["t"]], ep["starts"])
        if rec["failure"] != "unsolved":  # anchor 'end': the window's end, or earlier only if cells collide
            assert rec["t"] <= min(rec["window_start"] + rcfg.window, rec["policy_steps"])
        assert len({tuple(p) for p in ep["starts"].tolist()}) == len(ep["starts"])  # distinct cells
        # the stored expert plan, replayed from there in the env, moves as planned onto the goals
        t = jax.tree_util.tree_map(jnp.asarray, tasks_lib.make_task(obst, ep["starts"], goals))
        _, traj = env_lib.scan_actions(env_lib.EnvConfig(max_episode_steps=1000), t, jnp.asarray(ep["actions"], jnp.int32))
        assert not np.asarray(traj["blocked"]).any()
        np.testing.assert_array_equal(np.asarray(traj["positions"])[-1], goals)


def test_union_manifest_keeps_the_base_shards_and_resumes(made):
    root, base_cfg, rcfg, _, ckpt, m = made
    base = pd.read_manifest(root / "base")
    names = [s["file"] for s in m["shards"]]
    assert names == [s["file"] for s in base["shards"]] + ["recovery_00000.npz"]
    link = root / "union" / base["shards"][0]["file"]
    assert link.is_symlink() and link.read_bytes() == (root / "base" / base["shards"][0]["file"]).read_bytes()
    assert m["num_samples"] == base["num_samples"] + m["num_recovery_samples"] > base["num_samples"]
    all_eps = pd.load_episodes(root / "union")  # the trainer's loader takes the union as one dataset
    assert len(all_eps) == base["num_episodes"] + m["shards"][-1]["episodes"]
    before = (root / "union" / "recovery_00000.npz").read_bytes()
    again = rc.generate_recovery_dataset(root / "union", ckpt, root / "base", rcfg, shards=1, progress=False)
    assert again == m and (root / "union" / "recovery_00000.npz").read_bytes() == before
    heavy = rc.generate_recovery_dataset(root / "union", ckpt, root / "base", rcfg, shards=1, weight=3,
                                         progress=False)  # reweighting rewrites only the manifest
    assert [s["file"] for s in heavy["shards"]] == names[:-1] + ["recovery_00000.npz"] * 3
    assert len(pd.load_episodes(root / "union")) == base["num_episodes"] + 3 * m["shards"][-1]["episodes"]
    assert (root / "union" / "recovery_00000.npz").read_bytes() == before
    with pytest.raises(ValueError, match="another setting.*config"):
        rc.generate_recovery_dataset(root / "union", ckpt, root / "base", dataclasses.replace(rcfg, window=3),
                                     shards=1, progress=False)
    with pytest.raises(ValueError, match="map_seed_offset"):
        rc.generate_recovery_dataset(root / "u2", ckpt, root / "base",
                                     dataclasses.replace(rcfg, data=base_cfg), shards=1, progress=False)
    with pytest.raises(ValueError, match="window"):
        rc.RecoveryConfig(data=base_cfg, max_steps=12, window=12)
    assert json.loads((root / "union" / "manifest.json").read_text())["recovery"]["config"]["window"] == 4
