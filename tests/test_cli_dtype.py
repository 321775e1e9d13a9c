"""``--dtype`` (eval / sweep / render): the network policies compute at the dtype asked for, every result
record says which, and a policy without a network refuses it before any compute (as ``--checkpoint``)."""

from __future__ import annotations

import json

import jax
import pytest

from steam_jax import cli, evaluation, maps, runner, viz
from steam_jax.env import EnvConfig
from steam_jax.eval_plan import Arm, arm_record
from steam_jax.policies import registry
from steam_jax.policies.registry import make_policy

from jaxpr_walk import primitives  # tests/ helper

SMALL = ["--generator", "random", "--size", "8", "--num-maps", "2", "--agents", "3", "--max-steps", "10", "--quiet"]


def _boom(*args, **kwargs):
    raise AssertionError("computed before the refusal")


def _float_dots(pol) -> list[tuple[tuple[str, ...], str]]:
    """(operand dtypes, result dtype) of every floating-point dot_general in the traced (not compiled)
    rollout of one tiny episode, nested jaxprs (scan, while, custom_vjp, pjit) included."""
    cfg = EnvConfig("soft", "nothing", 4, 5)
    task = evaluation.task_for_spec(evaluation.EpisodeSpec("m", maps.random_map(0, 8, 8, 0.2), 3, 0), cfg)
    closed = jax.make_jaxpr(lambda p, t, k: runner.rollout(cfg, pol, p, t, k))(pol.params, task, jax.random.PRNGKey(0))

    return [(ins, out) for name, ins, out in primitives(closed.jaxpr)
            if name == "dot_general" and out.startswith(("float", "bfloat"))]


def test_policy_computes_at_the_dtype_asked_for(tiny_checkpoint):
    f32 = make_policy("mapf-gpt", checkpoint=str(tiny_checkpoint))  # default: float32
    bf16 = make_policy("mapf-gpt", checkpoint=str(tiny_checkpoint), dtype="bfloat16")
    assert f32.dtype == "float32" and bf16.dtype == "bfloat16"
    dots32, dots16 = _float_dots(f32), _float_dots(bf16)
    # 2 layers: qkv, 2 attention, proj, fc, proj each, plus the output head, all in the asked dtype;
    # bfloat16 is the default bf16_dot='f32-out' form: bf16 operands, float32 products
    assert len(dots32) == len(dots16) >= 13
    assert set(dots32) == {(("float32", "float32"), "float32")}
    assert set(dots16) == {(("bfloat16", "bfloat16"), "float32")}
    # the resume record keeps the dtype, so a bf16 run never continues an f32 one
    arm = arm_record(Arm("a", "mapf-gpt", checkpoint=str(tiny_checkpoint), dtype="bfloat16"), bf16)
    assert arm["dtype"] == "bfloat16"
    assert arm_record(Arm("a", "mapf-gpt", checkpoint=str(tiny_checkpoint)), f32)["dtype"] == "float32"
    assert "dtype" not in arm_record(Arm("g", "greedy"), make_policy("greedy"))
    with pytest.raises(ValueError, match="unknown dtype 'float16'"):
        make_policy("mapf-gpt", checkpoint=str(tiny_checkpoint), dtype="float16")


def test_bf16_eval_runs_and_records_the_dtype(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert cli.main(["eval", *SMALL, "--policy", "mapf-gpt", "--checkpoint", str(tiny_checkpoint), "--dtype", "bfloat16",
                     "--action-mode", "argmax", "--out", str(out)]) == 0
    assert "bfloat16 compute" in capsys.readouterr().out
    recs = json.loads(out.read_text())
    assert len(recs) == 2 and all(r["dtype"] == "bfloat16" and r["action_mode"] == "argmax" for r in recs)
    assert all(0.0 <= r["metrics"]["ISR"] <= 1.0 for r in recs)


def test_dtype_refused_for_policies_without_a_network(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(evaluation, "evaluate", _boom)
    monkeypatch.setattr(viz, "render_episode", _boom)
    for policy in ("greedy", "lacam"):
        for command in (["eval"], ["sweep"], ["render", "--out", str(tmp_path / "e.svg")]):
            assert cli.main([*command, *SMALL, "--policy", policy, "--dtype", "bfloat16"]) == 2
            err = capsys.readouterr().err
            assert f"policy {policy!r} has no compute dtype" in err and "drop --dtype" in err, (command, err)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("maps: {generator: random, size: 8, count: 1}\nenvironment: {num_agents: 2}\n"
                   "algorithms: {g: {name: greedy}}\n")
    assert cli.main(["eval", "--config", str(cfg), "--dtype", "bfloat16"]) == 2
    err = capsys.readouterr().err
    assert "--dtype applies to a single-policy eval" in err and "algorithms.<alias>.dtype" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.yaml"]  # nothing written


def test_config_dtype_key_per_algorithm(tiny_checkpoint, tmp_path, capsys):
    """``algorithms.<alias>.dtype`` in a YAML config: that arm computes (and records) bf16, the arm without
    the key float32; the key is part of the --out-dir fingerprint; bad values and a dtype on a policy
    without a network are refused when the config is read (nothing written)."""
    base = ("maps: {generator: random, size: 8, count: 2}\nenvironment: {num_agents: 3, max_episode_steps: 10}\n"
            f"algorithms:\n  f32: {{name: mapf-gpt, checkpoint: {tiny_checkpoint}, action_mode: argmax}}\n")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(base + f"  b16: {{name: mapf-gpt, checkpoint: {tiny_checkpoint}, action_mode: argmax, dtype: bfloat16}}\n")
    out = tmp_path / "out"
    assert cli.main(["eval", "--config", str(cfg), "--out-dir", str(out), "--quiet"]) == 0
    recs = {a: json.loads((out / f"{a}.json").read_text()) for a in ("f32", "b16")}
    assert [r["dtype"] for r in recs["f32"]] == ["float32"] * 2
    assert [r["dtype"] for r in recs["b16"]] == ["bfloat16"] * 2
    # the same directory with the bf16 arm turned float32 is another config
    cfg.write_text(base + f"  b16: {{name: mapf-gpt, checkpoint: {tiny_checkpoint}, action_mode: argmax}}\n")
    assert cli.main(["eval", "--config", str(cfg), "--out-dir", str(out), "--resume", "--quiet"]) == 2
    assert "holds results of another config" in capsys.readouterr().err
    for bad, msg in (("{name: mapf-gpt, dtype: float16}", "must be 'float32', 'bfloat16' or 'auto'"),
                     ("{name: greedy, dtype: bfloat16}", "policy 'greedy' has no network")):
        cfg.write_text(base.replace(f"  f32: {{name: mapf-gpt, checkpoint: {tiny_checkpoint}, action_mode: argmax}}\n",
                                    f"  x: {bad}\n"))
        assert cli.main(["eval", "--config", str(cfg), "--out-dir", str(tmp_path / "o2"), "--quiet"]) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "o2").exists()


def test_cpu_bf16_flags_are_read_from_cpuinfo(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    for flags, has in (("fpu sse avx2 avx512f", False), ("fpu avx2 avx512f avx512_bf16", True),
                       ("fpu avx2 amx_tile amx_bf16", True), ("avx512_bf16x", False)):
        cpuinfo.write_text(f"processor\t: 0\nmodel name\t: X\nflags\t\t: {flags}\n\nprocessor\t: 1\nflags\t: {flags}\n")
        registry.cpu_has_bf16.cache_clear()
        assert registry.cpu_has_bf16(str(cpuinfo)) is has, flags
    assert registry.cpu_has_bf16(str(tmp_path / "absent")) is False  # no /proc/cpuinfo (macOS): float32
    registry.cpu_has_bf16.cache_clear()


@pytest.mark.parametrize("bf16_cpu", [True, False])
def test_auto_dtype_picks_by_cpu_and_records_what_ran(bf16_cpu, tiny_checkpoint, tmp_path, monkeypatch):
    """'auto' (the CLI's default for a network policy): MAPF-GPT in bf16 on a CPU with bf16 arithmetic, else
    float32; PRIMAL2 always float32; the arm, the policy and every record hold the resolved dtype."""
    monkeypatch.setattr(registry, "cpu_has_bf16", lambda *a: bf16_cpu)
    want = "bfloat16" if bf16_cpu else "float32"
    assert registry.resolve_dtype("mapf-gpt", "auto") == want
    assert registry.resolve_dtype("primal2", "auto") == "float32"
    assert registry.resolve_dtype("mapf-gpt", None) is None and registry.resolve_dtype("mapf-gpt", "float32") == "float32"
    assert Arm("a", "mapf-gpt", dtype="auto").dtype == want
    assert Arm("a", "mapf-gpt").dtype is None  # the library's default stays float32
    assert make_policy("mapf-gpt", checkpoint=str(tiny_checkpoint), dtype="auto").dtype == want
    with pytest.raises(ValueError, match="policy 'greedy' has no compute dtype"):
        Arm("g", "greedy", dtype="auto")
    out = tmp_path / "r.json"
    assert cli.main(["eval", *SMALL, "--policy", "mapf-gpt", "--checkpoint", str(tiny_checkpoint),
                     "--action-mode", "argmax", "--out", str(out)]) == 0
    assert [r["dtype"] for r in json.loads(out.read_text())] == [want] * 2
    # greedy gets no dtype from the default (it runs no network)
    assert cli.main(["eval", *SMALL, "--out", str(tmp_path / "g.json")]) == 0
    assert all("dtype" not in r for r in json.loads((tmp_path / "g.json").read_text()))
