"""Refusals that must come before any compute: unwritable outputs of the training/data commands, a
start that would overwrite an existing run, a missing default checkpoint (one error type for every
policy), and the eval config's per-algorithm ``chunk_size`` (applied, or refused when invalid)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import jax
import pytest

from steam_jax import cli, eval_config, evaluation
from steam_jax.policies import registry
from steam_jax.policies.checkpoints import MissingCheckpointError
from steam_jax.policies.mapf_gpt import checkpoint as gpt_ckpt
from steam_jax.policies.primal2 import policy as p2_policy
from steam_jax.train import core, primal2_data, primal2_trainer, trainer


def _boom(*args, **kwargs):
    raise AssertionError("computed before the refusal")


@pytest.fixture
def blocker(tmp_path):
    b = tmp_path / "a-file"
    b.write_text("not a directory")
    return b


# (the in-process refusals of every command's unwritable output: tests/test_cli_e2e.py)
def test_unwritable_output_through_the_real_entry_point(tmp_path, blocker):
    """The installed command path (a fresh interpreter): one error line, exit 2, no traceback."""
    for argv in (["train-primal2", "--data", str(tmp_path), "--out", str(blocker / "run")],
                 ["export", "--to", "mapf-gpt-torch", str(tmp_path / "in.msgpack"), str(blocker / "x.pt")]):
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "steam_jax.cli", *argv], capture_output=True, text=True, timeout=120)
        assert p.returncode == 2, (argv, p.stderr)
        assert "Traceback" not in p.stderr and f"{blocker} is not a directory" in p.stderr, p.stderr
        assert time.perf_counter() - t0 < 60, argv
    assert os.listdir(tmp_path) == ["a-file"]


# ----------------------------------------------------------------------------- existing runs

TRAINERS = {
    # command, the trainer module, what runs first after the up-front checks
    "train": (trainer, ("init_params", "load_train_state", "_Stream")),
    "train-primal2": (primal2_trainer, ("load_train_state", "_Lanes")),
}


@pytest.mark.parametrize("command", sorted(TRAINERS))
def test_existing_run_is_not_overwritten(command, tmp_path, capsys, monkeypatch):
    mod, first = TRAINERS[command]
    for name in first:
        monkeypatch.setattr(mod, name, _boom)
    monkeypatch.setattr(primal2_trainer.data_lib, "read_manifest", _boom)
    out = tmp_path / "run"
    out.mkdir()
    state = out / mod.STATE_FILE
    state.write_bytes(b"an earlier run's state")
    other = tmp_path / "other.msgpack"
    other.write_bytes(b"another run's state")
    base = [command, "--data", str(tmp_path / "data"), "--out", str(out)]
    assert cli.main(base) == 2  # a fresh start on top of a run
    assert f"{state} exists: pass resume=True (--resume)" in capsys.readouterr().err
    for extra in (["--resume-from", str(other)], ["--resume", "--resume-from", str(other)]):
        assert cli.main(base + extra) == 2  # another run's continuation would replace this one
        assert f"--resume-from {other} would overwrite it" in capsys.readouterr().err
    assert state.read_bytes() == b"an earlier run's state"
    # continuing the run in place passes the check (and reaches the checkpoint loading)
    for extra in (["--resume"], ["--resume-from", str(state)]):
        with pytest.raises(AssertionError, match="computed before"):
            cli.main(base + extra)
    assert sorted(os.listdir(out)) == [mod.STATE_FILE]


def test_check_run_dir_without_a_run(tmp_path):
    for kw in ({"resume": False}, {"resume": False, "resume_from": tmp_path / "x"}):
        core.check_run_dir(tmp_path / "missing", "s.msgpack", **kw)  # nothing to overwrite
        core.check_run_dir(tmp_path, "s.msgpack", **kw)


# ----------------------------------------------------------------------------- default checkpoints


@pytest.mark.parametrize("policy,mod,var", [("mapf-gpt", gpt_ckpt, gpt_ckpt.CHECKPOINT_ENV),
                                            ("primal2", p2_policy, p2_policy.CHECKPOINT_ENV)])
def test_missing_default_checkpoint_is_one_clear_error(policy, mod, var, tmp_path, monkeypatch, capsys):
    nowhere = tmp_path / "nowhere"
    monkeypatch.setattr(mod, "_REPO_CHECKPOINTS", nowhere)
    monkeypatch.delenv(var, raising=False)
    with pytest.raises(MissingCheckpointError) as e:
        registry.default_checkpoint(policy)
    assert isinstance(e.value, FileNotFoundError) and isinstance(e.value, ValueError)
    msg = str(e.value)
    assert str(nowhere) in msg and "--checkpoint" in msg and f"${var}" in msg and "convert" in msg
    monkeypatch.setenv(var, str(tmp_path / "gone.msgpack"))
    with pytest.raises(MissingCheckpointError, match=f"\\${var}={tmp_path / 'gone.msgpack'} does not exist"):
        registry.default_checkpoint(policy)
    present = tmp_path / "here.msgpack"
    present.write_bytes(b"")
    monkeypatch.setenv(var, str(present))
    assert registry.default_checkpoint(policy) == str(present)
    # the CLI reports it as an error line (a FileNotFoundError used to escape as a traceback)
    monkeypatch.delenv(var)
    monkeypatch.setattr(evaluation, "evaluate", _boom)
    small = ["--generator", "random", "--size", "8", "--num-maps", "1", "--agents", "2", "--max-steps", "4", "--quiet"]
    assert cli.main(["eval", *small, "--policy", policy]) == 2
    assert f"no {'MAPF-GPT' if policy == 'mapf-gpt' else 'PRIMAL2'} checkpoint" in capsys.readouterr().err


def test_default_checkpoint_of_weightless_and_unknown_policies():
    assert registry.default_checkpoint("greedy") is None and registry.default_checkpoint("lacam") is None
    with pytest.raises(ValueError, match="unknown policy 'ppo'"):
        registry.default_checkpoint("ppo")


def test_config_out_dir_fingerprint_covers_the_default_checkpoint(tiny_checkpoint, tmp_path, monkeypatch, capsys):
    """--config --out-dir: the default checkpoint is resolved and hashed into the run's fingerprint, so
    a resume after the default file changed is refused instead of mixing two models' episodes."""
    from steam_jax.policies.mapf_gpt import GPTConfig, init_params, save_checkpoint

    ckpt = tmp_path / "default.msgpack"
    shutil.copyfile(tiny_checkpoint, ckpt)
    monkeypatch.setenv(gpt_ckpt.CHECKPOINT_ENV, str(ckpt))

    class Started(Exception):
        pass

    def started(*args, **kwargs):
        raise Started

    monkeypatch.setattr(evaluation, "evaluate", started)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("maps: {generator: random, size: 8, count: 1}\nenvironment: {num_agents: 2, max_episode_steps: 4}\n"
                   "algorithms: {g: {name: mapf-gpt}}\n")
    argv = ["eval", "--config", str(cfg), "--out-dir", str(tmp_path / "out"), "--quiet", "--resume"]
    with pytest.raises(Started):
        cli.main(argv)
    original = ckpt.read_bytes()
    save_checkpoint(ckpt, GPTConfig(n_layer=2, n_head=2, n_embd=16),
                    init_params(GPTConfig(n_layer=2, n_head=2, n_embd=16), jax.random.PRNGKey(1)))
    assert cli.main(argv) == 2
    assert "holds results of another config" in capsys.readouterr().err
    ckpt.write_bytes(original)  # the same weights again: the same run
    with pytest.raises(Started):
        cli.main(argv)


# ----------------------------------------------------------------------------- eval config chunk_size


def test_config_chunk_size_is_validated_and_kept_out_of_the_plan_record():
    from steam_jax.eval_plan import arm_record
    from steam_jax.policies.registry import make_policy

    def algo(**kw):
        return eval_config.parse_config({"algorithms": {"g": {"name": "greedy", **kw}}}).algorithms[0]

    for bad in (0, -2, "8", 2.5, True):
        with pytest.raises(ValueError, match=r"algorithms\.g\.chunk_size .* integer >= 1"):
            algo(chunk_size=bad)
    assert algo(chunk_size=8).chunk_size == 8 and algo().chunk_size is None
    # results do not depend on chunking, so neither does the arm (the record a resumed run compares)
    greedy = make_policy("greedy")
    assert algo(chunk_size=8) == algo() and arm_record(algo(chunk_size=8), greedy) == arm_record(algo(), greedy)
    assert "chunk_size" not in arm_record(algo(chunk_size=8), greedy)


def test_config_chunk_size_reaches_evaluate(tmp_path, monkeypatch, capsys):
    seen = []
    real = evaluation.run_arm

    def spy(env_config, arm, *args, chunk_size, **kwargs):
        seen.append((arm.alias, chunk_size))
        return real(env_config, arm, *args, chunk_size=chunk_size, **kwargs)

    monkeypatch.setattr(evaluation, "run_arm", spy)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("maps: {generator: random, size: 8, count: 1}\n"
                   "environment: {num_agents: 2, max_episode_steps: 4, seed: {grid_search: [0, 1, 2]}}\n"
                   "algorithms: {a: {name: greedy, chunk_size: 1}, b: {name: greedy}}\n")
    out = tmp_path / "out"
    assert cli.main(["eval", "--config", str(cfg), "--out-dir", str(out), "--chunk-size", "2", "--quiet"]) == 0
    assert seen == [("a", 1), ("b", 2)]
    a, b = (json.loads((out / f"{k}.json").read_text()) for k in "ab")
    # three episodes in chunks of one equal the same episodes in chunks of two (but for wall time)
    def strip(recs):
        return [{k: v for k, v in r["metrics"].items() if not k.startswith("runtime")} for r in recs]

    assert len(a) == 3 and strip(a) == strip(b)


def test_refused_dataset_calls_leave_no_directory(tmp_path):
    from steam_jax.train import data

    for gen in (data.generate_dataset, primal2_data.generate_dataset):
        with pytest.raises(ValueError, match="budget and workers must be"):
            gen(tmp_path / "d", budget=0, progress=False)
    assert os.listdir(tmp_path) == []
