"""Every ``steam-jax`` command end to end at a tiny size (8x8 maps, a few agents and steps), plus the
harness's refusals that must come before any compute (unwritable outputs, a checkpoint given to a
policy without weights)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
import xml.etree.ElementTree as ET

import pytest

from conftest import host_devices_env
from steam_jax import cli, eval_config, evaluation, maps, viz
from steam_jax.policies.mapf_gpt import load_checkpoint
from steam_jax.policies.mapf_gpt.checkpoint import CHECKPOINT_ENV

SMALL = ["--generator", "random", "--size", "8", "--num-maps", "2", "--agents", "3", "--max-steps", "10", "--quiet"]


def _json(path):
    return json.loads(path.read_text())


def _boom(*args, **kwargs):
    raise AssertionError("computed before the refusal")


@pytest.fixture
def no_compute(monkeypatch):
    """Anything past the up-front checks (building maps or tasks, evaluating, rendering, running the
    expert, training) fails the test."""
    from steam_jax.policies.mapf_gpt import export
    from steam_jax.train import data, ddg, primal2_data, primal2_trainer, trainer

    for mod, name in [(evaluation, "evaluate"), (evaluation, "task_for_spec"), (maps, "random_map"),
                      (maps, "benchmark_maps"), (viz, "render_episode"), (eval_config, "load_config"),
                      (data, "generate_dataset"), (trainer, "train"), (primal2_data, "generate_dataset"),
                      (primal2_trainer, "train"), (ddg, "run_ddg"), (export, "export_torch_checkpoint")]:
        monkeypatch.setattr(mod, name, _boom)


def test_unwritable_output_fails_before_any_compute(tmp_path, capsys, no_compute):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    bad = blocker / "sub"
    cfg = tmp_path / "c.yaml"
    cfg.write_text("environment: {num_agents: 2}\nalgorithms: {g: {name: greedy}}\n")
    cases = [
        ["eval", *SMALL, "--out", str(bad / "r.json")],
        ["eval", "--config", str(cfg), "--out-dir", str(bad)],
        ["sweep", *SMALL, "--out-dir", str(bad)],
        ["tune", "--family", "maze", "--size", "8", "--agents", "3", "--out", str(bad / "t.json")],
        ["render", *SMALL, "--out", str(bad / "e.svg")],
        ["render", *SMALL, "--out", str(tmp_path / "e.svg"), "--gif", str(bad / "e.gif")],
        ["demo", "--out-dir", str(blocker)],
        ["data", "--out", str(bad), "--budget", "1"],
        ["train", "--data", str(tmp_path), "--out", str(bad)],
        ["train", "--data", str(tmp_path), "--out", str(blocker)],  # the run directory is a file
        ["data-primal2", "--out", str(bad), "--budget", "1"],
        ["train-primal2", "--data", str(tmp_path), "--out", str(bad)],
        ["train-primal2", "--data", str(tmp_path), "--out", str(blocker)],
        ["finetune", "--out", str(bad), "--rounds", "1"],
        ["convert", str(tmp_path / "in.pt"), str(bad / "out.msgpack")],
        ["export", "--to", "mapf-gpt-torch", str(tmp_path / "in.msgpack"), str(bad / "out.pt")],
    ]
    for argv in cases:
        t0 = time.perf_counter()
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert str(blocker) in err and "not a directory" in err, (argv, err)
        assert time.perf_counter() - t0 < 10, argv
    assert sorted(os.listdir(tmp_path)) == ["a-file", "c.yaml"]  # nothing written anywhere


def test_checkpoint_for_a_policy_without_weights_is_refused(tmp_path, capsys, tiny_checkpoint, monkeypatch):
    monkeypatch.setattr(evaluation, "evaluate", _boom)
    for policy in ("greedy", "lacam"):
        assert cli.main(["eval", *SMALL, "--policy", policy, "--checkpoint", str(tiny_checkpoint)]) == 2
        assert f"policy {policy!r} takes no checkpoint" in capsys.readouterr().err
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"maps: {{generator: random, size: 8, count: 1}}\nenvironment: {{num_agents: 2}}\n"
                   f"algorithms: {{g: {{name: greedy, checkpoint: {tiny_checkpoint}}}}}\n")
    assert cli.main(["eval", "--config", str(cfg)]) == 2
    assert "policy 'greedy' takes no checkpoint" in capsys.readouterr().err


def test_eval_steam_with_shield_and_stall_escape(tmp_path, capsys):
    # (--compare-steam, both arms, runs in test_demo_at_a_tiny_size)
    out = tmp_path / "r.json"
    argv = ["eval", *SMALL, "--steam", "--shield", "cs-pibt", "--stall-escape", "2", "--out", str(out)]
    assert cli.main(argv) == 0
    assert "| greedy-STEAM+cs-pibt+stall2 | 3 | 2 |" in capsys.readouterr().out
    recs = _json(out)
    assert [r["algorithm"] for r in recs] == ["greedy-STEAM+cs-pibt+stall2"] * 2
    assert all(r["action_mode"] == "argmax" for r in recs)
    assert all(r["metrics"]["blocked"] == 0 for r in recs)  # the shield's contract: no move is blocked
    assert os.listdir(tmp_path) == ["r.json"]  # the partial file is gone once the run is complete


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """``steam-jax data`` then ``steam-jax train`` at the smallest size: (dataset dir, run dir)."""
    root = tmp_path_factory.mktemp("e2e")
    data, run = root / "data", root / "run"
    assert cli.main(["data", "--out", str(data), "--budget", "1", "--max-shards", "1", "--maps-per-shard", "1",
                     "--agents", "2", "--time-limit", "2", "--quiet"]) == 0
    assert cli.main(["train", "--data", str(data), "--out", str(run), "--n-layer", "1", "--n-head", "2",
                     "--n-embd", "16", "--batch-size", "8", "--micro-batch", "8", "--max-iters", "2",
                     "--warmup-iters", "1", "--eval-samples", "8", "--eval-batch", "8", "--dtype", "float32",
                     "--quiet"]) == 0
    return data, run


def test_data_and_train(trained):
    data, run = trained
    manifest = _json(data / "manifest.json")
    assert len(manifest["shards"]) == 1 and manifest["num_samples"] > 0
    assert sum(manifest["label_counts"]) == manifest["num_samples"]
    cfg, _ = load_checkpoint(run / "policy.msgpack")
    assert (cfg.n_layer, cfg.n_head, cfg.n_embd) == (1, 2, 16)
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if r["kind"] == "train"] == [1, 2]


def test_eval_mapf_gpt_with_steam_samples_by_default(trained, tmp_path, capsys):
    out = tmp_path / "r.json"
    ckpt = trained[1] / "policy.msgpack"
    assert cli.main(["eval", *SMALL, "--policy", "mapf-gpt", "--checkpoint", str(ckpt), "--steam", "--out", str(out)]) == 0
    assert "sample actions" in capsys.readouterr().out
    recs = _json(out)
    assert [r["algorithm"] for r in recs] == ["mapf-gpt-STEAM"] * 2
    assert all(r["action_mode"] == "sample" and r["temperature"] == 1.0 for r in recs)


def test_eval_devices_equals_one_device(tmp_path):
    """``--devices 2`` (two forced host devices: a subprocess, the flag must precede jax's start)
    gives the same records as one device, with sampled actions and the stall escape's random moves."""
    script = textwrap.dedent(
        f"""
        import json, sys, jax
        from steam_jax import cli
        assert len(jax.devices()) == 2, jax.devices()
        args = {SMALL!r} + ["--action-mode", "sample", "--stall-escape", "2", "--seeds", "0:3", "--chunk-size", "4"]
        for d in ("1", "2"):
            assert cli.main(["eval", *args, "--devices", d, "--out", sys.argv[1] + d + ".json"]) == 0
        """
    )
    env = host_devices_env(2)
    prefix = str(tmp_path / "dev")
    out = subprocess.run([sys.executable, "-c", script, prefix], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    one, two = (_json(tmp_path / f"dev{d}.json") for d in "12")
    strip = lambda rs: [{**r, "metrics": {k: v for k, v in r["metrics"].items() if not k.startswith("runtime")}} for r in rs]  # noqa: E731
    assert len(one) == 6 and strip(one) == strip(two)


def test_sweep_writes_results_summary_and_heatmap(tmp_path, capsys):
    out = tmp_path / "sw"
    assert cli.main(["sweep", *SMALL, "--alpha", "0,2", "--gamma-time", "0,8", "--out-dir", str(out)]) == 0
    assert "4 settings x 2 episodes" in capsys.readouterr().out
    recs = _json(out / "sweep_results.json")
    labels = sorted({r["algorithm"] for r in recs})
    assert len(recs) == 8 and len(labels) == 4 and labels[0] == "greedy-STEAM[alpha=0,gamma_time=0]"
    summary = _json(out / "sweep_summary.json")
    assert [r["episodes"] for r in summary["rows"]] == [2] * 4 and summary["action_mode"] == "argmax"
    assert "greedy-STEAM" + summary["best"]["label"] in labels
    assert (out / "sweep_heatmap.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_render_svg_and_gif_with_steam_and_shield(tmp_path, capsys):
    svg, gif = tmp_path / "e.svg", tmp_path / "e.gif"
    assert cli.main(["render", *SMALL, "--steam", "--shield", "cs-pibt", "--out", str(svg), "--gif", str(gif)]) == 0
    assert "greedy-STEAM+cs-pibt, argmax actions" in capsys.readouterr().out
    root = ET.parse(svg).getroot()
    assert root.tag == "{http://www.w3.org/2000/svg}svg"
    assert len(root.findall(".//{http://www.w3.org/2000/svg}circle")) == 4 * 3  # 3 agents: body + 3 trail dots
    assert gif.read_bytes()[:6] == b"GIF89a"
    assert sorted(os.listdir(tmp_path)) == ["e.gif", "e.svg"]  # no temporary files left


@pytest.mark.torch
def test_convert_official_layout(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    import torch_reference as tr

    pt = tmp_path / "official.pt"
    torch.save(tr.official_checkpoint(tr.make_model(2, 2, 16, seed=0), compiled_prefix=True), pt)
    out = tmp_path / "converted.msgpack"
    assert cli.main(["convert", str(pt), str(out)]) == 0
    assert f"converted {pt} -> {out}" in capsys.readouterr().out
    cfg, params = load_checkpoint(out)
    assert (cfg.n_layer, cfg.n_head, cfg.n_embd) == (2, 2, 16)


def test_demo_at_a_tiny_size(tmp_path, monkeypatch, capsys):
    # no checkpoint: the documented greedy fallback (the MAPF-GPT arm is the same eval/render code)
    monkeypatch.setenv(CHECKPOINT_ENV, str(tmp_path / "none.msgpack"))
    out = tmp_path / "demo"
    assert cli.main(["demo", "--out-dir", str(out), "--quiet", "--num-maps", "1", "--agents", "2", "--max-steps", "8"]) == 0
    printed = capsys.readouterr().out
    assert "greedy baseline" in printed
    assert "| CSR | ISR |" in printed and "primal2_reward" not in printed  # PRIMAL2's reward: primal2 tables only
    recs = _json(out / "results.json")
    assert [(r["algorithm"], r["env_grid_search"]["map_name"]) for r in recs] == [
        ("greedy", "validation-mazes-seed-000"), ("greedy-STEAM", "validation-mazes-seed-000")]
    assert all(r["metrics"]["steps"] <= 8 for r in recs)
    ET.parse(out / "episode.svg")
    assert sorted(os.listdir(out)) == ["episode.svg", "results.json"]
