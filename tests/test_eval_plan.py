"""One evaluation plan: ``eval`` flags and ``eval --config`` build the same ``EvalPlan`` (hence the same
record a resumed run compares), and a plan is refused, naming the problem, before anything runs."""

from __future__ import annotations

import textwrap

import pytest

from steam_jax import cli, evaluation, maps
from steam_jax.env import EnvConfig
from steam_jax.eval_plan import Arm, EvalPlan, make_specs
from steam_jax.steam import SteamConfig


@pytest.fixture
def captured(monkeypatch):
    """The prepared plans ``cli.main`` hands to ``evaluation.evaluate`` (which then runs nothing)."""
    seen = []

    def evaluate(plan, **kw):
        prepared = plan if isinstance(plan, evaluation.Prepared) else evaluation.prepare(plan)
        seen.append(prepared)
        metrics = {k: 0.0 for k in ("CSR", "ISR", "SoC", "makespan", "runtime_per_step", "agent_density")}
        return [{"algorithm": a.alias + label, "env_grid_search": {"map_name": "m", "num_agents": 2, "seed": 0},
                 "action_mode": a.action_mode, "metrics": metrics} for a in prepared.arms for label in a.labels or [""]]

    monkeypatch.setattr(evaluation, "evaluate", evaluate)
    return seen


def test_flags_and_config_build_the_same_plan(tmp_path, captured):
    a, b = maps.random_map(1, 8, 8, 0.2), maps.random_map(2, 8, 8, 0.2)
    (tmp_path / "maps.yaml").write_text(f"A: |-\n{textwrap.indent(a, '  ')}\nB: |-\n{textwrap.indent(b, '  ')}\n")
    flags = ["eval", "--maps", str(tmp_path / "maps.yaml"), "--agents", "2", "--agents", "3", "--seeds", "0:2",
             "--max-steps", "10", "--on-target", "finish", "--compare-steam", "--steam-alpha", "0.5", "--shield", "cs-pibt",
             "--stall-escape", "2", "--action-mode", "sample", "--temperature", "0.5", "--seed", "3",
             "--policy-option", "beta=1.5", "--quiet"]
    assert cli.main(flags) == 0
    arm = "{name: greedy, options: {beta: 1.5}, shield: cs-pibt, stall_escape: 2, action_mode: sample, temperature: 0.5, seed: 3"
    (tmp_path / "c.yaml").write_text(
        "maps: maps.yaml\nenvironment: {on_target: finish, max_episode_steps: 10, num_agents: {grid_search: [2, 3]}, "
        "seed: {grid_search: [0, 1]}}\nalgorithms:\n"
        f"  greedy+cs-pibt+stall2: {arm}}}\n  greedy-STEAM+cs-pibt+stall2: {arm}, steam: {{alpha: 0.5}}}}\n")
    assert cli.main(["eval", "--config", str(tmp_path / "c.yaml"), "--quiet", "--chunk-size", "7"]) == 0
    from_flags, from_config = captured
    assert from_flags.plan == from_config.plan  # chunk sizes change no result, so they are not compared
    assert from_flags.record == from_config.record
    steam_arm = from_config.plan.arms[1]
    # the config's STEAM arm was set to the env it runs in, as the flags' is
    assert (steam_arm.steam.episode_steps, steam_arm.steam.on_target, steam_arm.steam.alpha) == (10, "finish", 0.5)
    assert [len(p.plan.specs) for p in captured] == [8, 8] and from_config.plan.chunk_size == 7


def test_sweep_builds_one_arm_with_its_grid(tmp_path, captured):
    assert cli.main(["sweep", "--generator", "random", "--size", "8", "--num-maps", "1", "--max-steps", "6",
                     "--alpha", "0,1", "--gamma-time", "4", "--quiet"]) == 0
    (arm,) = captured[0].plan.arms
    assert arm.alias == "greedy-STEAM" and dict(arm.sweep) == {"alpha": (0.0, 1.0), "gamma_time": (4.0,)}
    assert captured[0].arms[0].labels == ("[alpha=0,gamma_time=4]", "[alpha=1,gamma_time=4]")
    assert captured[0].record["arms"][0]["sweep"] == {"alpha": [0.0, 1.0], "gamma_time": [4.0]}


def test_bad_plans_are_refused_before_anything_runs(monkeypatch):
    monkeypatch.setattr(evaluation, "run_arm", lambda *a, **k: pytest.fail("computed before the refusal"))
    env = EnvConfig(max_episode_steps=6)
    specs = make_specs({"m": maps.random_map(0, 8, 8, 0.2)}, [2], [0])
    cases = [
        ((Arm("g"), Arm("g", stall_escape=1)), "two arms are named 'g'"),
        ((Arm("g"), Arm("s", sweep={"alpha": [0.0]})), "arm 's': a sweep grid is over STEAM's params"),
        ((Arm("g"), Arm("t", temperature=0.0)), "arm 't': temperature must be a finite number > 0"),
        ((Arm("g"), Arm("o", options={"checkpoint": "x"})), "arm 'o': option 'checkpoint' is set by the arm's"),
        ((Arm("g"), Arm("x", options={"nope": 1})), "arm 'x': policy 'greedy' takes no option(s) ['nope']"),
        ((Arm("g"), Arm("w", steam=SteamConfig(), sweep={"alfa": [1.0]})), "arm 'w': unknown STEAM hyper-parameter 'alfa'"),
        ((Arm("g"), Arm("m", action_mode="greedy")), "arm 'm': action_mode must be 'argmax' or 'sample'"),
        ((Arm("g", policy="ppo"),), "arm 'g': unknown policy 'ppo'"),
        ((), "the plan has no arms"),
    ]
    for arms, msg in cases:
        with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[").replace("]", r"\]")):
            evaluation.evaluate(EvalPlan(env, specs, arms), progress=False)
    with pytest.raises(ValueError, match="two different maps are named 'm'"):
        evaluation.prepare(EvalPlan(env, specs + make_specs({"m": maps.random_map(1, 8, 8, 0.2)}, [2], [0]), (Arm("g"),)))
    with pytest.raises(ValueError, match="cannot place 99 agents"):  # the tasks too, before the first arm runs
        evaluation.evaluate(EvalPlan(env, make_specs({"m": maps.random_map(0, 8, 8, 0.2)}, [99], [0]), (Arm("g"),)))
