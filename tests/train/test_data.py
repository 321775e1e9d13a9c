"""Imitation-data pipeline: history/labels, dedup, wait capping, tokens vs the tokenizer, shards."""

from __future__ import annotations

import json

import numpy as np
import pytest

from steam_jax import cost2go
from steam_jax.experts import plan_to_actions
from steam_jax.policies.mapf_gpt.tokenizer import tokenize
from steam_jax.train import data as D

# ----------------------------------------------------------------------------- history / labels


def test_history_hand_built():
    # 1 agent, T = 3: actions r, d, w
    hist = D.build_history(np.array([[4], [2], [0]]))
    assert hist.shape == (4, 1, 5)
    assert hist[0, 0].tolist() == [-1, -1, -1, -1, -1]
    assert hist[1, 0].tolist() == [-1, -1, -1, -1, 4]
    assert hist[2, 0].tolist() == [-1, -1, -1, 4, 2]
    # final step: newest entry is 'w' (0) instead of step 2's action (here also 0)
    assert hist[3, 0].tolist() == [-1, -1, 4, 2, 0]
    # final-step quirk when the last step is a move: that move is replaced by a wait
    hist = D.build_history(np.array([[1], [1], [1], [1], [1], [3]]))
    assert hist[5, 0].tolist() == [1, 1, 1, 1, 1]
    assert hist[6, 0].tolist() == [1, 1, 1, 1, 0]


def test_labels_goal_waits_hand_built():
    # agent 0 moves at steps 0 and 2, then waits; agent 1 never moves; agent 2 moves at the last step
    actions = np.array([[4, 0, 1], [0, 0, 1], [2, 0, 3], [0, 0, 4]])  # (T=4, N=3)
    lab = D.build_labels(actions)
    assert lab.shape == (5, 3)
    assert lab[:, 0].tolist() == [4, 0, 2, 5, 5]  # after its last move (t=2): 5
    assert lab[:, 1].tolist() == [0, 0, 0, 0, 0]  # never moved: no 5 (official: last index = len)
    assert lab[:, 2].tolist() == [1, 1, 3, 4, 5]  # t = T gets the appended 0 -> after last move -> 5


def test_dedup_keeps_first_occurrence_in_order():
    t = np.zeros((5, 256), np.int8)
    t[1, 0] = 1
    t[3, 0] = 1  # duplicate of row 1 (different label: the label is not part of the key)
    t[4, 5] = 7
    lab = np.array([0, 1, 2, 3, 4], np.int8)
    tt, ll, dups = D.dedup_samples(t, lab)
    assert dups == 2  # rows 2 and 3 duplicate rows 0 and 1
    assert ll.tolist() == [0, 1, 4]
    np.testing.assert_array_equal(tt, t[[0, 1, 4]])


def _cap_reference(labels):
    """Line-by-line restatement of the official loop (counts not updated on 5 -> 0)."""
    acts, keep = list(labels), [True] * len(labels)
    made = [acts.count(a) for a in range(6)]
    cur = len(acts)
    for i in reversed(range(len(acts))):
        if acts[i] == 5:
            if made[0] + made[5] > cur // 5:
                keep[i] = False
                made[5] -= 1
                cur -= 1
            else:
                acts[i] = 0
    return np.array(keep), np.array(acts)


def test_cap_goal_waits_hand_computed():
    # 10 samples: three 1s, two 0s, five 5s. #0+#5 = 7 > 10//5 = 2 -> drop 5s from the end:
    # from the end: drop (7 > 10//5), drop (6 > 9//5), drop (5 > 8//5), drop (4 > 7//5), drop (3 > 6//5):
    # all five 5s go; nothing is converted.
    lab = np.array([1, 5, 0, 1, 5, 5, 0, 1, 5, 5])
    keep, new = D.cap_goal_waits(lab)
    assert keep.tolist() == [True, False, True, True, False, False, True, True, False, False]
    # 10 samples: eight 1s, one 0, one 5 -> #0+#5 = 2, not > 10//5 = 2: the 5 is converted to 0, not dropped
    lab = np.array([1, 1, 1, 1, 5, 1, 1, 1, 0, 1])
    keep, new = D.cap_goal_waits(lab)
    assert keep.all() and new.tolist() == [1, 1, 1, 1, 0, 1, 1, 1, 0, 1]
    # mixed: 15 samples, 9 moves, 6 fives: 6 > 3 drop (cur 14), 5 > 2 drop (13), 4 > 2 drop (12),
    # 3 > 2 drop (11), 2 > 2 false -> the two earliest 5s become 0
    lab = np.array([5, 1, 5, 2, 5, 3, 5, 4, 5, 1, 5, 2, 3, 4, 1])
    keep, new = D.cap_goal_waits(lab)
    assert (~keep).sum() == 4
    assert np.flatnonzero(~keep).tolist() == [4, 6, 8, 10]
    assert new[keep].tolist() == [0, 1, 0, 2, 3, 4, 1, 2, 3, 4, 1]


@pytest.mark.parametrize("seed", range(20))
def test_cap_goal_waits_matches_official_loop(seed):
    rng = np.random.default_rng(seed)
    lab = rng.choice(6, size=rng.integers(1, 60), p=[0.1, 0.15, 0.15, 0.1, 0.1, 0.4])
    keep, new = D.cap_goal_waits(lab)
    rk, rn = _cap_reference(lab)
    assert keep.tolist() == rk.tolist()
    assert new.tolist() == rn.tolist()
    assert set(new[keep].tolist()) <= {0, 1, 2, 3, 4}


# ----------------------------------------------------------------------------- replay -> tokens


@pytest.fixture(scope="module")
def solved():
    cfg = D.DataConfig()
    name, kind, grid, starts, goals = D.instance_for(cfg, 3, 8)
    assert kind == "maze" and name == "train-maze-seed-131"
    paths = D.solve_instance(grid, starts, goals, time_limit=10.0, pad_to=21)
    return grid, starts, goals, paths


def test_tokens_of_replayed_solution_equal_tokenizer(solved):
    grid, starts, goals, paths = solved
    t1, n, _ = paths.shape
    assert np.array_equal(paths[0], starts) and np.array_equal(paths[-1], goals)
    tok, lab = D.trajectory_samples(grid, paths, goals, pad_to=21)
    assert tok.shape == (n * t1, 256) and tok.dtype == np.int8
    fields = cost2go.distance_fields(grid, goals)
    moves = {(0, 0): 0, (-1, 0): 1, (1, 0): 2, (0, -1): 3, (0, 1): 4}
    for t in range(t1):
        # history restated from the official generator: moves into t-4..t, 'n'-padded; at the final
        # step the last move is dropped and 'w' appended
        hist = np.full((n, 5), -1, np.int32)
        for i in range(n):
            last = t if t < t1 - 1 else t - 1
            mv = [moves[tuple(paths[k, i] - paths[k - 1, i])] for k in range(max(1, t - 4), last + 1)]
            if t == t1 - 1 and t >= 1:
                mv = mv + [0]
            hist[i, 5 - len(mv):] = mv
        want = np.asarray(tokenize(grid, paths[t], goals, fields, hist, variant="training"))
        np.testing.assert_array_equal(tok.reshape(n, t1, 256)[:, t], want.astype(np.int8), err_msg=f"t={t}")
    # labels are the executed (= planned, replay checked) actions, 0 then 5 after the last move
    acts = plan_to_actions(paths)
    lab = lab.reshape(n, t1)
    for i in range(n):
        moved = np.flatnonzero(acts[:, i] != 0)
        for t in range(t1):
            a = acts[t, i] if t < t1 - 1 else 0
            expect = 5 if len(moved) and t > moved[-1] else a
            assert lab[i, t] == expect


def test_pad_changes_no_token(solved):
    grid, starts, goals, paths = solved
    a, la = D.trajectory_samples(grid, paths, goals, pad_to=None)
    b, lb = D.trajectory_samples(grid, paths, goals, pad_to=24)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(la, lb)


def test_trajectory_rejects_unsolved(solved):
    grid, starts, goals, paths = solved
    with pytest.raises(ValueError, match="goals"):
        D.trajectory_samples(grid, paths[:-1], goals)


def test_benchmark_seeds_refused():
    with pytest.raises(ValueError, match="benchmark"):
        D.DataConfig(map_seed_offset=0)


# ----------------------------------------------------------------------------- shards


def test_generate_resume_manifest_and_mismatch(tmp_path):
    cfg = D.DataConfig(maps_per_shard=1, agents=(3,), tasks_per_map=1, maze_fraction=0.5)
    out = tmp_path / "ds"
    m = D.generate_dataset(out, cfg, budget=1, workers=1, max_shards=2, progress=False)
    assert len(m["shards"]) == 1 and m["num_samples"] > 0  # budget reached after the first shard
    m = D.generate_dataset(out, cfg, budget=10**9, workers=1, max_shards=2, progress=False)
    assert [s["file"] for s in m["shards"]] == ["shard_00000.npz", "shard_00001.npz"]
    assert {s["maps"][0].split("-")[1] for s in m["shards"]} == {"maze", "random"}
    mtime = (out / "shard_00000.npz").stat().st_mtime_ns
    m2 = D.generate_dataset(out, cfg, budget=10**9, workers=1, max_shards=2, progress=False)
    assert (out / "shard_00000.npz").stat().st_mtime_ns == mtime  # existing shards are skipped
    assert m2["num_samples"] == m["num_samples"]
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*"))
    tok, lab, files = D.load_dataset(out)
    assert len(tok) == m["num_samples"] == sum(m["label_counts"])
    assert lab.max() <= 4 and tok.dtype == np.int8
    assert json.loads((out / "manifest.json").read_text())["config"] == cfg.to_dict()
    with pytest.raises(ValueError, match="agents"):
        D.generate_dataset(out, D.DataConfig(maps_per_shard=1, agents=(4,), maze_fraction=0.5), budget=5, progress=False)


def test_unsolved_instances_are_counted_and_skipped(tmp_path, monkeypatch):
    # instance with 1 agent: its goal lies behind a wall (no solution); with 2 agents: a real one
    real = D.instance_for

    def fake(cfg, m, n, s=0):
        if n == 1:
            grid = np.zeros((3, 3), bool)
            grid[:, 1] = True
            return "walled", "maze", grid, np.array([[0, 0]], np.int32), np.array([[0, 2]], np.int32)
        return real(cfg, m, n, s)

    monkeypatch.setattr(D, "instance_for", fake)
    cfg = D.DataConfig(maps_per_shard=1, agents=(1, 2))
    st = D.generate_shard(cfg, 0, tmp_path)
    assert st["instances"] == 2 and st["unsolved"] == 1 and st["solved"] == 1 and st["num_samples"] > 0
    tok, lab, _ = D.load_dataset(tmp_path, ["shard_00000.npz"])
    assert len(tok) == st["num_samples"] == sum(st["label_counts"])
