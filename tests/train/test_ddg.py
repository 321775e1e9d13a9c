"""Active fine-tuning (steam_jax.train.ddg): failure detection, expert labels from the failure point,
and an exactly resumable fine-tuning loop, all at tiny size."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

from steam_jax import tasks as tasks_lib
from steam_jax.env import EnvConfig
from steam_jax.policies.greedy import make_greedy_policy
from steam_jax.train import data as data_lib
from steam_jax.train import ddg, shards, trainer
from steam_jax.train.ddg import collect

# A corridor with one side pocket: two greedy agents meet head-on and can never pass (soft collisions
# block the swap), while the expert can (one ducks into the pocket).
CORRIDOR = np.array([[0, 0, 0, 0, 0, 0],
                     [1, 1, 0, 1, 1, 1]], bool)
STARTS = np.array([[0, 0], [0, 5]])
GOALS = np.array([[0, 5], [0, 0]])


def _corridor_rollout(cfg):
    env_cfg = EnvConfig(collision_system="soft", on_target="nothing", max_episode_steps=cfg.max_episode_steps)
    fn = ddg.policy_rollout_fn(env_cfg, make_greedy_policy(), "argmax", 1.0, True)
    task = tasks_lib.make_task(CORRIDOR, STARTS, GOALS)
    policy_params = make_greedy_policy().params
    return ddg.run_episodes(fn, policy_params, [task], [jax.random.PRNGKey(0)], chunk=1,
                            shape=(cfg.pad_to, cfg.pad_to))


def test_forced_deadlock_yields_expert_labels_from_the_failure_point():
    cfg = ddg.DDGConfig(max_episode_steps=16, window=4, min_gain=0, label_steps=0, time_limit=5.0,
                        detector="progress")
    roll = _corridor_rollout(cfg)
    pos = roll["positions"][0]
    # greedy: both step towards each other twice, then push against each other forever
    np.testing.assert_array_equal(pos[2], [[0, 2], [0, 3]])
    np.testing.assert_array_equal(pos[16], [[0, 2], [0, 3]])
    assert roll["CSR"][0] == 0.0 and roll["steps"][0] == 16
    np.testing.assert_array_equal(roll["actions"][0][:3], [[4, 3], [4, 3], [4, 3]])

    inst = [("corridor", CORRIDOR, STARTS, GOALS)]
    tokens, labels, records = ddg.collect_failures(cfg, inst, roll)
    rec = records[0]
    # failure = the start of the first window without progress: t = 2, a deadlocked pair (0, 1)
    assert (rec["failure"], rec["t"], rec["pair"], rec["involved"]) == ("deadlock", 2, [0, 1], [0, 1])
    assert rec["expert"] == "solved" and rec["kept"] and rec["samples"] == len(labels) > 0

    # the expert plans from exactly the rollout's joint state at the failure point
    paths, status, _ = collect._solve_job((CORRIDOR, pos[2], GOALS, 5.0, 0, cfg.pad_to, 0))
    assert status == "solved"
    np.testing.assert_array_equal(paths[0], pos[2])
    np.testing.assert_array_equal(paths[-1], GOALS)
    assert rec["expert_makespan"] == len(paths) - 1
    # ... and the samples are that plan's, made as data.py makes them, with the policy's history
    raw_tok, raw_lab = data_lib.trajectory_samples(CORRIDOR, paths, GOALS, pad_to=cfg.pad_to,
                                                   prefix_actions=roll["actions"][0][:2])
    t1 = len(paths)
    h = slice(121 + 4, 121 + 9)  # slot 0's five history tokens, oldest first
    np.testing.assert_array_equal(raw_tok[0, h], [44, 44, 44, 49, 49])  # n n n r r: agent 0 moved right twice
    np.testing.assert_array_equal(raw_tok[t1, h], [44, 44, 44, 48, 48])  # n n n l l: agent 1 moved left twice
    np.testing.assert_array_equal(raw_tok[0, 131:133], [20, 21])  # agent 0 sees agent 1 at (0, +1)
    assert (raw_lab[0], raw_lab[t1]) != (4, 3)  # the expert does not repeat the blocked greedy moves
    ft, fl, _ = data_lib.filter_map_samples(raw_tok, raw_lab)
    np.testing.assert_array_equal(tokens, ft)
    np.testing.assert_array_equal(labels, fl)


def test_gap_rule_starts_the_expert_where_the_policy_lost_most():
    """MAPF-GPT-DDG's rule on the corridor: greedy walks two steps each (t = 0..2), then jams."""
    cfg = ddg.DDGConfig(max_episode_steps=16, window=4, min_gain=3, label_steps=0, time_limit=5.0)
    roll = _corridor_rollout(cfg)
    inst = [("corridor", CORRIDOR, STARTS, GOALS)]
    tokens, labels, records = ddg.collect_failures(cfg, inst, roll)
    rec = records[0]
    # optimal sums of costs, by hand: from the starts one agent waits in the pocket (1, 2) while the other
    # passes, 7 + 5 = 12; from the jam (0, 2) / (0, 3) agent 0 ducks in and out, 5 + 3 = 8.
    assert rec["expert_costs"] == [12, 8, 8, 8, 8]  # probes at t = 0, 4, 8, 12, 16
    # losses: window [0, 4) spent 8 and brought the expert's cost 12 -> 8 (loss 4); each later window
    # spent 8 for nothing (loss 8). The first of the worst starts at t = 4.
    assert (rec["failure"], rec["t"], rec["delta"], rec["involved"]) == ("degraded", 4, 8.0, [0, 1])
    assert rec["kept"] and rec["samples"] == len(labels) > 0
    paths, status, _ = collect._solve_job((CORRIDOR, roll["positions"][0][4], GOALS, 5.0, 0, cfg.pad_to, 0))
    raw_tok, raw_lab = data_lib.trajectory_samples(CORRIDOR, paths, GOALS, pad_to=cfg.pad_to,
                                                   prefix_actions=roll["actions"][0][:4])
    ft, fl, _ = data_lib.filter_map_samples(raw_tok, raw_lab)
    np.testing.assert_array_equal(tokens, ft)
    np.testing.assert_array_equal(labels, fl)
    # a loss below min_gain is no failure
    _, labels, records = ddg.collect_failures(dataclasses.replace(cfg, min_gain=9), inst, roll)
    assert records[0]["failure"] == "none" and records[0]["t"] == -1 and len(labels) == 0


def test_worst_window_by_hand():
    from steam_jax.train.ddg import detect

    goals = np.array([[0, 3], [0, 0]])
    # agent 0 walks (0, 0) -> (0, 3) in 3 steps; agent 1 leaves its goal at t = 1 and is back at t = 5
    pos = np.array([[[0, t if t <= 3 else 3], [0, 0 if t in (0, 5, 6) else 1]] for t in range(7)])
    unf = detect.unfinished(pos, goals, 6)
    np.testing.assert_array_equal(unf.sum(axis=0), [3, 5])  # agent 1: off its goal until its last arrival at t = 5
    assert detect.plan_cost(pos, goals) == 8
    times = detect.probe_times(6, 4)
    assert times == [0, 4, 6]
    # expert costs from t = 0 (3: agent 1 never leaves) and t = 4 (1: agent 1 one step away); 0 at the goals
    t, delta, deltas = detect.worst_window(unf, times, [3, 1, 0])
    np.testing.assert_array_equal(deltas, [7 + 1 - 3, 1 + 0 - 1])  # windows spent 3 + 4 and 0 + 1
    assert (t, delta) == (0, 5.0)
    # no expert plan from t = 4: both windows touch it, so neither can be chosen (loss -inf)
    t, delta, deltas = detect.worst_window(unf, times, [3, float("nan"), 0])
    assert np.isneginf(deltas).all() and (t, delta) == (0, -np.inf)
    with pytest.raises(ValueError, match="one expert cost per probe"):
        detect.worst_window(unf, times, [3, 1])


def test_label_steps_keep_the_first_steps_of_every_agent():
    cfg = ddg.DDGConfig(max_episode_steps=16, window=4, min_gain=0, label_steps=2, time_limit=5.0)
    roll = _corridor_rollout(cfg)
    paths, _, _ = collect._solve_job((CORRIDOR, roll["positions"][0][2], GOALS, 5.0, 0, cfg.pad_to, 0))
    full_tok, _ = data_lib.trajectory_samples(CORRIDOR, paths, GOALS, pad_to=cfg.pad_to,
                                              prefix_actions=roll["actions"][0][:2])
    tok, lab, _ = ddg.failure_samples(CORRIDOR, paths, GOALS, roll["actions"][0][:2], pad_to=cfg.pad_to, label_steps=2)
    t1 = len(paths)
    want = full_tok[[0, 1, t1, t1 + 1]]  # agent 0 t=0,1 and agent 1 t=0,1 (no duplicates, no goal waits here)
    np.testing.assert_array_equal(tok, want)


def test_prefix_history_continues_a_plan_exactly():
    """A plan cut at step s, with the first s moves as prefix, gives exactly the full plan's tokens from s on."""
    from steam_jax import experts

    sol = experts.solve(CORRIDOR, STARTS, GOALS, time_limit=5.0, seed=0)
    paths = sol.paths
    acts = experts.plan_to_actions(paths)
    t1, n = paths.shape[:2]
    full, _ = data_lib.trajectory_samples(CORRIDOR, paths, GOALS)
    for s in (1, 3, t1 - 2):
        tail, _ = data_lib.trajectory_samples(CORRIDOR, paths[s:], GOALS, prefix_actions=acts[:s])
        want = full.reshape(n, t1, -1)[:, s:].reshape(-1, full.shape[1])
        np.testing.assert_array_equal(tail, want)
    with pytest.raises(ValueError, match="prefix_actions must be"):
        data_lib.trajectory_samples(CORRIDOR, paths, GOALS, prefix_actions=np.zeros((2, n + 1), int))
    with pytest.raises(ValueError, match="-1..4"):
        data_lib.trajectory_samples(CORRIDOR, paths, GOALS, prefix_actions=np.full((2, n), 7))


def _detect(pos, goals, steps, window):
    grid = np.zeros((1, 2, 8), bool)  # two free rows of 8 cells
    return ddg.detect_failures(grid, np.asarray(pos)[None], np.asarray(goals)[None], np.array([steps]), window=window)


def test_detect_stall_clean_and_unsolved_episodes():
    goals = [[1, 7], [0, 0]]
    # agent 0 walks along row 1 to its goal; agent 1 (goal (0, 0)) oscillates between columns 4 and 3
    traj = [[[1, min(t, 7)], [0, 3 if t % 2 else 4]] for t in range(12)]
    out = _detect(traj, goals, 11, 3)
    # agent 1's cost-to-go: 4 3 4 3 ...: window [0, 3] ends lower (3 < 4), window [1, 4] does not (4 >= 3)
    assert ddg.KINDS[out["kind"][0]] == "stall" and out["t"][0] == 1
    np.testing.assert_array_equal(out["agents"][0], [False, True])
    # a clean, solved episode (waiting on a goal is no stall): no failure
    clean = [[[1, min(t, 7)], [0, max(4 - t, 0)]] for t in range(8)]
    out = _detect(clean, goals, 7, 3)
    assert ddg.KINDS[out["kind"][0]] == "none" and out["t"][0] == -1 and out["solved"][0]
    # unsolved, but its only window (k = 7) makes progress: the failure point is the step with the
    # lowest summed cost-to-go (agent 0 sits on its goal; agent 1's distance 5 4 3 2 1 2 3 4)
    unsolved = [[[1, 7], [0, c]] for c in (5, 4, 3, 2, 1, 2, 3, 4)]
    out = _detect(unsolved, goals, 7, 7)
    assert ddg.KINDS[out["kind"][0]] == "unsolved" and out["t"][0] == 4 and not out["solved"][0]
    np.testing.assert_array_equal(out["agents"][0], [False, True])
    with pytest.raises(ValueError, match="window"):
        _detect(unsolved, goals, 7, 8)


def test_config_and_seed_ranges_are_checked(tmp_path):
    with pytest.raises(ValueError, match="benchmark"):
        ddg.DDGConfig(map_seed_offset=100)
    with pytest.raises(ValueError, match="window"):
        ddg.DDGConfig(window=128, max_episode_steps=128)
    cfg = ddg.DDGConfig(map_seed_offset=1000, episodes_per_round=10, eval_map_seed_offset=1050)
    with pytest.raises(ValueError, match="overlap the held-out"):
        ddg.run_ddg(cfg, tmp_path / "r", rounds=6, init_checkpoint=tmp_path / "x.msgpack", progress=False)
    with pytest.raises(ValueError, match="exactly one"):
        ddg.run_ddg(cfg, tmp_path / "r", rounds=1, progress=False)
    assert not (tmp_path / "r").exists()


# ----------------------------------------------------------------------------- the loop, tiny

TC = trainer.TrainConfig(n_layer=1, n_head=2, n_embd=16, batch_size=8, micro_batch=8, lr=1e-3, warmup_iters=0,
                         max_iters=10, dtype="float32", ckpt_every_s=1e9)
# agents=(3, 4): a round mixes agent counts (as the CLI default 16/24/32 does), which once crashed the collect
CFG = ddg.DDGConfig(episodes_per_round=2, agents=(3, 4), max_episode_steps=16, window=4, min_gain=0, time_limit=5.0,
                    label_steps=8, steps_per_round=2, eval_episodes=2, eval_agents=(4,), rollout_chunk=2,
                    eval_chunk=2, lr=1e-3, new_fraction=0.5)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from steam_jax.policies.mapf_gpt import init_params, save_checkpoint

    d = tmp_path_factory.mktemp("ddg")
    init = save_checkpoint(d / "init.msgpack", TC.model_config(), init_params(TC.model_config(), jax.random.PRNGKey(1)))
    old = d / "old"
    rng = np.random.default_rng(0)
    data_lib.write_shard(old / "shard_00000.npz", rng.integers(0, 67, (64, 256)).astype(np.int8),
                         rng.integers(0, 5, 64).astype(np.int8), {})
    shards.write_manifest(data_lib.KIND, old, config=None, num_samples=64,
                          shards=[{"file": "shard_00000.npz", "num_samples": 64, "shard": 0}])
    kw = dict(init_checkpoint=init, train_config=TC, old_data=old, progress=False, plot=False)
    straight = ddg.run_ddg(CFG, d / "straight", rounds=2, **kw)
    return d, kw, straight


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in ("cpu_s_round", "cpu_hours_total", "wall_s_total")} for r in rows]


def test_loop_runs_rounds_and_logs_the_curve(setup):
    d, _, out = setup
    run = d / "straight"
    assert out["completed_round"] == 2 and [r["round"] for r in out["curve"]] == [0, 1, 2]
    rows = out["curve"]
    assert rows[0]["new_samples"] == 0 and rows[0]["train_step"] is None
    assert rows[1]["new_samples"] > 0  # a random tiny model fails, the expert labels its failures
    assert rows[2]["expert_samples_total"] == rows[1]["new_samples"] + rows[2]["new_samples"]
    assert [r["train_step"] for r in rows[1:]] == [2, 4]  # params-only start: step 0, 2 steps per round
    assert rows[2]["train_samples_total"] == 4 * TC.batch_size
    assert sum(rows[1]["failures"].values()) == CFG.episodes_per_round
    assert rows[-1]["cpu_hours_total"] > rows[0]["cpu_hours_total"] > 0
    assert sum(r["best"] for r in rows) == 1
    best = json.loads((run / "best.json").read_text())
    assert rows[best["round"]]["best"] and (run / "best.msgpack").is_file()
    assert (run / "curve.jsonl").read_text().count("\n") == 3
    assert json.loads((run / "state.json").read_text()) == {"completed_round": 2, "phases": {}}
    assert not (run / "round_001" / "mix").exists() and not (run / "round_002" / "mix").exists()
    col = json.loads((run / "round_001" / "collect.json").read_text())
    ep = col["episodes"][0]
    assert ep["failure"] in ddg.KINDS and "map" in ep
    man = data_lib.read_manifest(run / "round_001" / "new")
    tok, lab, _ = data_lib.load_dataset(run / "round_001" / "new")
    assert man["num_samples"] == len(lab) == rows[1]["new_samples"] and tok.shape[1] == 256
    # the training mix of round 2 held both rounds' new samples and as many old ones (new_fraction 0.5)
    mix = json.loads((run / "round_002" / "train.json").read_text())["mix"]
    assert mix["new_samples"] == rows[2]["expert_samples_total"]
    assert mix["old_samples"] == min(64, mix["new_samples"])
    # the maps of the two rounds differ (fresh maps each round)
    maps1 = {e["map"] for e in col["episodes"]}
    maps2 = {e["map"] for e in json.loads((run / "round_002" / "collect.json").read_text())["episodes"]}
    assert not maps1 & maps2


def test_resumed_round_continues_exactly(setup, monkeypatch):
    d, kw, straight = setup
    run = d / "resumed"
    ddg.run_ddg(CFG, run, rounds=1, **kw)  # stop after round 1 ...
    real = trainer.make_train_step
    calls = []

    def interrupted(cfg):
        step = real(cfg)

        def wrapped(*a):
            calls.append(1)
            if len(calls) == 2:
                raise RuntimeError("simulated crash in the middle of round 2's training")
            return step(*a)

        return wrapped

    monkeypatch.setattr(trainer, "make_train_step", interrupted)
    with pytest.raises(RuntimeError, match="simulated crash"):
        ddg.run_ddg(CFG, run, rounds=2, ckpt_every_s=0.0, progress=False, plot=False)  # ... crash mid-round 2
    monkeypatch.setattr(trainer, "make_train_step", real)
    mid = trainer.load_train_state(run / "round_002" / "train" / trainer.STATE_FILE)
    assert mid[3] == 3  # one of round 2's two steps was done and checkpointed
    assert not (run / "round_002" / "train.json").exists()
    state = json.loads((run / "state.json").read_text())  # the state says where the run stands
    assert state["completed_round"] == 1 and list(state["phases"]) == ["collect"]
    assert state["phases"]["collect"] == json.loads((run / "round_002" / "collect.json").read_text())
    out = ddg.run_ddg(CFG, run, rounds=2, progress=False, plot=False)  # resume: no init arguments needed
    assert _strip(out["curve"]) == _strip(straight["curve"])
    a = trainer.load_train_state(d / "straight" / "round_002" / "train" / trainer.STATE_FILE)
    b = trainer.load_train_state(run / "round_002" / "train" / trainer.STATE_FILE)
    assert a[3] == b[3] == 4
    for x, y in zip(jax.tree_util.tree_leaves((a[1], a[2])), jax.tree_util.tree_leaves((b[1], b[2]))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # params and AdamW state, bit for bit
    for r in (1, 2):
        ta, la, _ = data_lib.load_dataset(d / "straight" / f"round_{r:03d}" / "new")
        tb, lb, _ = data_lib.load_dataset(run / f"round_{r:03d}" / "new")
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(la, lb)
    # asking again changes nothing; another config is refused with the differing field named
    again = ddg.run_ddg(CFG, run, rounds=2, progress=False, plot=False)
    assert _strip(again["curve"]) == _strip(straight["curve"])
    with pytest.raises(ValueError, match="window: run 4 vs requested 5"):
        ddg.run_ddg(dataclasses.replace(CFG, window=5), run, rounds=2, progress=False)


def test_phases_recorded_in_the_state_or_in_files_of_an_older_run(setup, tmp_path):
    """A phase the state records is skipped (its result file rewritten from the state if the run stopped
    between the two writes); a state from before the phase record takes the round's result files."""
    import shutil

    d, kw, straight = setup
    run = tmp_path / "run"
    shutil.copytree(d / "straight", run)
    r2 = run / "round_002"
    collect_json, train_json, shard = ((r2 / f).read_bytes() for f in ("collect.json", "train.json", "new/shard_00000.npz"))
    # stopped after committing round 2's train phase to the state, before writing its copy
    phases = {k: json.loads((r2 / f"{k}.json").read_text()) for k in ("collect", "train")}
    (run / "state.json").write_text(json.dumps({"completed_round": 1, "phases": phases}))
    (r2 / "train.json").unlink()
    (r2 / "eval.json").unlink()
    out = ddg.run_ddg(CFG, run, rounds=2, progress=False, plot=False)
    assert _strip(out["curve"]) == _strip(straight["curve"])
    assert json.loads((r2 / "train.json").read_text()) == phases["train"]
    # an older run's state ({"completed_round": 1} only): collect and train done by their files
    (run / "state.json").write_text(json.dumps({"completed_round": 1}))
    (r2 / "eval.json").unlink()
    out = ddg.run_ddg(CFG, run, rounds=2, progress=False, plot=False)
    assert _strip(out["curve"]) == _strip(straight["curve"])
    assert [(r2 / f).read_bytes() for f in ("collect.json", "train.json", "new/shard_00000.npz")] == \
        [collect_json, train_json, shard]  # not redone
    assert json.loads((run / "state.json").read_text()) == {"completed_round": 2, "phases": {}}


def test_cli_finetune_resumes_with_the_stored_config(setup, capsys):
    from steam_jax.cli import main

    d, _, straight = setup
    # only --out and --rounds: every DDG flag comes from the stored run, nothing is left to do
    assert main(["finetune", "--out", str(d / "straight"), "--rounds", "2", "--quiet"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["completed_round"] == 2 and printed["best"]["round"] == straight["best"]["round"]
    assert main(["finetune", "--out", str(d / "straight"), "--rounds", "2", "--window", "5", "--quiet"]) == 2
    assert "window: run 4 vs requested 5" in capsys.readouterr().err
    assert main(["finetune", "--out", str(d / "new"), "--rounds", "1", "--quiet"]) == 2
    assert "exactly one" in capsys.readouterr().err


def test_evaluate_held_out_repeats_the_rounds_eval_and_takes_a_dtype(setup, monkeypatch):
    """The public held-out evaluation (used by experiments/eval/gpt_learning_curve.py to pair checkpoints
    with the DDG rounds) gives round 0's numbers episode for episode, and hands ``dtype`` to the policy."""
    from steam_jax.policies.mapf_gpt import load_checkpoint

    d, _, _ = setup
    cfg, params = load_checkpoint(d / "init.msgpack")
    again = ddg.evaluate_held_out(CFG, cfg, jax.tree_util.tree_map(jax.numpy.asarray, params))
    logged = json.loads((d / "straight" / "round_000" / "eval.json").read_text())
    assert again["per_episode"] == logged["per_episode"] and again["CSR"] == logged["CSR"]

    seen = []
    real = collect._rollout_fn  # cached per (config, dtype): delegate, so the f32 rollout is not rebuilt

    def spy(*a):
        seen.append(a[5])
        return real(*a)

    monkeypatch.setattr(collect, "_rollout_fn", spy)
    p = jax.tree_util.tree_map(jax.numpy.asarray, params)
    bf = ddg.evaluate_held_out(CFG, cfg, p, dtype="bfloat16")
    assert [(e["map"], e["agents"]) for e in bf["per_episode"]] == [(e["map"], e["agents"]) for e in logged["per_episode"]]
    # None: the config's rollout_dtype, which the rounds' evaluation and collection use
    ddg.evaluate_held_out(dataclasses.replace(CFG, rollout_dtype="bfloat16"), cfg, p)
    ddg.evaluate_held_out(CFG, cfg, p)
    assert seen == ["bfloat16", "bfloat16", "float32"]


def test_rollout_dtype_is_checked_and_a_run_stored_before_it_resumes_as_float32(setup, tmp_path):
    d, kw, _ = setup
    with pytest.raises(ValueError, match="rollout_dtype"):
        ddg.DDGConfig(rollout_dtype="float16")
    # a run whose ddg.json predates the field: same config resumes (nothing to do), bfloat16 is refused
    import shutil
    old = tmp_path / "old_run"
    shutil.copytree(d / "straight", old)
    meta = json.loads((old / "ddg.json").read_text())
    del meta["ddg_config"]["rollout_dtype"]
    (old / "ddg.json").write_text(json.dumps(meta))
    out = ddg.run_ddg(CFG, old, rounds=2, **kw)
    assert out["completed_round"] == 2
    with pytest.raises(ValueError, match="rollout_dtype: run 'float32' vs requested 'bfloat16'"):
        ddg.run_ddg(dataclasses.replace(CFG, rollout_dtype="bfloat16"), old, rounds=2, **kw)
    # ... and one that predates the detector ran the progress rule
    for k in ("detector", "probe_refine_iters", "label_refine_iters"):
        del meta["ddg_config"][k]
    (old / "ddg.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="detector: run 'progress' vs requested 'gap'"):
        ddg.run_ddg(dataclasses.replace(CFG, detector="gap"), old, rounds=2, **kw)
    assert ddg.run_ddg(dataclasses.replace(CFG, detector="progress"), old, rounds=2, **kw)["completed_round"] == 2
