"""A new per-step metric, a new policy and a new action filter join from outside the package, with
no edit to the runner, the CLI or ``evaluation``: each is registered here, as a user would."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import cli, env, evaluation, maps, metrics, runner, shields
from steam_jax.policies import registry
from steam_jax.policies.base import Policy, stateless_init
from steam_jax.policies.greedy import greedy_logits
from steam_jax.types import Task

CFG = env.EnvConfig(max_episode_steps=12)
TINY = ["--generator", "random", "--size", "8", "--num-maps", "1", "--agents", "3", "--max-steps", "12",
        "--seeds", "0,1", "--quiet"]


def on_goal_steps() -> metrics.Accumulator:
    """Toy metric: agent-steps that END on the agent's goal, summed over agents and steps."""
    return metrics.Accumulator(
        init=lambda state: jnp.float32(0.0),
        update=lambda acc, state, info, actions: acc + jnp.sum(info.on_goal),
        finalize=lambda acc, final_state: {"on_goal_steps": acc},
        name="on_goal_steps")


def make_lazy_greedy(*, max_episode_steps, period=2):
    """Toy policy: greedy on steps divisible by ``period``, wait otherwise."""
    def apply(params, state, obs, key):
        del key
        wait = jnp.zeros((obs.positions.shape[0], 5), jnp.float32).at[:, 0].set(1.0)
        return jnp.where(obs.step % params["period"] == 0, greedy_logits(obs), wait), state

    return Policy(init=stateless_init, apply=apply, params={"period": jnp.int32(period)}, name="lazy-greedy",
                  episode_steps=max_episode_steps)


def make_freeze(*, collision_system):
    """Toy action filter: every agent waits (so nothing ever moves)."""
    del collision_system
    return shields.ActionFilter(init=lambda p, obs, key: jnp.int32(0),
                                apply=lambda p, s, obs, logits, actions, key: (jnp.zeros_like(actions), s + 1),
                                name="freeze")


@pytest.fixture
def toys():
    registry.register("lazy-greedy", make_lazy_greedy, description="test toy")
    shields.register_filter("freeze", make_freeze, description="test toy")
    yield
    registry.unregister("lazy-greedy")
    shields.unregister_filter("freeze")


def _corridor():
    # one agent walks 3 cells right to its goal in a 1x5 corridor: on its goal after steps 3, 4, ...
    obst = np.zeros((1, 5), bool)
    return Task(obstacles=jnp.asarray(obst), starts=jnp.asarray([[0, 0], [0, 4]], jnp.int32),
                goals=jnp.asarray([[[0, 3]], [[0, 4]]], jnp.int32), map_shape=jnp.asarray([1, 5], jnp.int32))


def test_toy_accumulator_appears_in_metrics():
    from steam_jax.policies.greedy import make_greedy_policy

    greedy = make_greedy_policy()
    out = runner.rollout(CFG, greedy, greedy.params, _corridor(), jax.random.PRNGKey(0),
                         accumulators=(on_goal_steps(),))
    # agent 1 starts on its goal and stays (on goal after steps 1, 2, 3); agent 0 arrives at step 3,
    # when all are on goal and the episode ends: 3 + 1 agent-steps
    assert float(out.metrics["steps"]) == 3.0
    assert float(out.metrics["on_goal_steps"]) == 4.0
    assert "on_goal_steps" not in runner.rollout(CFG, greedy, greedy.params, _corridor(), jax.random.PRNGKey(0)).metrics
    with pytest.raises(ValueError, match="moves"):  # a name clash is refused, not overwritten
        clash = metrics.Accumulator(init=lambda s: 0.0, update=lambda a, s, i, x: a,
                                    finalize=lambda a, s: {"moves": a}, name="clash")
        runner.rollout(CFG, greedy, greedy.params, _corridor(), jax.random.PRNGKey(0), accumulators=(clash,))


def test_toy_accumulator_joins_evaluation_records():
    specs = evaluation.make_specs({"m": maps.random_map(0, 8, 8, 0.2)}, [3], [0, 1])
    recs = evaluation.evaluate(evaluation.EvalPlan(CFG, specs, (evaluation.Arm("g", "greedy"),)), progress=False,
                               accumulators=(on_goal_steps(),))
    for r in recs:
        assert r["metrics"]["on_goal_steps"] >= r["metrics"]["ISR"] * 3  # an arrival counts at least once
        assert "primal2_reward" not in r["metrics"]  # the default accumulators were replaced


def test_toy_policy_runs_through_evaluation_and_the_cli_by_name(toys, tmp_path):
    assert "lazy-greedy" in registry.names()
    specs = evaluation.make_specs({"m": maps.random_map(0, 8, 8, 0.2)}, [3], [0, 1])
    arm = evaluation.build_arm(evaluation.Arm("lazy", "lazy-greedy"), CFG)
    pol, filters = arm.policy, arm.filters
    assert pol.name == "lazy-greedy" and filters == ()
    recs = evaluation.evaluate_policy(CFG, pol, pol.params, specs, algorithm="lazy", progress=False)
    # the records are the policy's own episodes
    tasks = evaluation.stack_tasks([evaluation.task_for_spec(s, CFG) for s in specs])
    keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(0), k) for k in range(len(specs))])
    direct = runner.batch_rollout(CFG, make_lazy_greedy(max_episode_steps=12), pol.params, tasks, keys)
    assert [r["metrics"]["moves"] for r in recs] == np.asarray(direct.metrics["moves"]).tolist()
    with pytest.raises(ValueError, match="takes no checkpoint"):
        registry.make_policy("lazy-greedy", checkpoint="x.msgpack")
    with pytest.raises(ValueError, match="period"):  # options reach the builder, unknown ones are named
        registry.make_policy("lazy-greedy", speed=2)
    assert int(registry.make_policy("lazy-greedy", period=3).params["period"]) == 3

    out = tmp_path / "r.json"
    assert cli.main(["eval", *TINY, "--policy", "lazy-greedy", "--out", str(out)]) == 0
    got = json.loads(out.read_text())
    assert {r["algorithm"] for r in got} == {"lazy-greedy"} and len(got) == 2


def test_toy_filter_runs_by_name_in_evaluation_and_the_cli(toys, tmp_path):
    assert "freeze" in shields.filter_names()
    specs = evaluation.make_specs({"m": maps.random_map(0, 8, 8, 0.2)}, [3], [0, 1])
    arm = evaluation.build_arm(evaluation.Arm("g", "greedy", shield="freeze"), CFG)
    pol, filters = arm.policy, arm.filters
    assert [f.name for f in filters] == ["freeze"]
    recs = evaluation.evaluate_policy(CFG, pol, pol.params, specs, algorithm="g", filters=filters, progress=False)
    for r in recs:  # nothing moves, so no pogema task (starts off their goals) is solved
        assert r["metrics"]["moves"] == 0 and r["metrics"]["CSR"] == 0.0 and r["metrics"]["steps"] == 12

    out = tmp_path / "r.json"
    assert cli.main(["eval", *TINY, "--shield", "freeze", "--out", str(out)]) == 0
    assert all(r["metrics"]["moves"] == 0 for r in json.loads(out.read_text()))


def test_installed_packages_join_through_entry_points(monkeypatch):
    import importlib.metadata

    from steam_jax._registry import Registry

    reg = Registry("policy", "steam_jax.policies")
    loaded = []

    class EntryPoint:  # what importlib.metadata yields for `[project.entry-points."steam_jax.policies"]`
        def load(self):
            return lambda: (loaded.append(1), reg.add("from-a-package", "entry"))

    monkeypatch.setattr(importlib.metadata, "entry_points",
                        lambda group: [EntryPoint()] if group == "steam_jax.policies" else [])
    reg.add("built-in", "entry")
    assert reg.get("built-in") == "entry" and not loaded  # a known name scans no installed package
    assert reg.get("from-a-package") == "entry" and reg.names() == ("built-in", "from-a-package")
    assert loaded == [1]  # loaded once
    with pytest.raises(ValueError, match=r"unknown policy 'nope'; expected one of \('built-in', 'from-a-package'\)"):
        reg.get("nope")


def test_toy_policy_runs_through_eval_config_with_its_option(toys, tmp_path, capsys, monkeypatch):
    """The registered toy's builder option reaches it from a config (``options:``) and from the flags
    (``--policy-option``): the same plan arm, the same episodes; another option is another plan."""
    cfg = tmp_path / "c.yaml"
    body = ("maps: {generator: random, size: 8, count: 1}\nenvironment: {num_agents: 3, max_episode_steps: 12, "
            "seed: {grid_search: [0, 1]}}\nalgorithms:\n  every: {name: lazy-greedy, options: {period: 1}}\n"
            "  once: {name: lazy-greedy, options: {period: 1000}}\n")
    cfg.write_text(body)
    out = tmp_path / "out"
    assert cli.main(["eval", "--config", str(cfg), "--out-dir", str(out), "--quiet"]) == 0
    every, once = (json.loads((out / f"{a}.json").read_text()) for a in ("every", "once"))
    # period 1000 in 12 steps: greedy at step 0 only, so at most one move per agent
    assert all(r["metrics"]["moves"] <= 3 for r in once) and sum(r["metrics"]["moves"] for r in every) > 6
    flags = tmp_path / "f.json"
    assert cli.main(["eval", *TINY, "--policy", "lazy-greedy", "--policy-option", "period=1000", "--out", str(flags)]) == 0
    strip = lambda recs: [{k: v for k, v in r["metrics"].items() if not k.startswith("runtime")} for r in recs]  # noqa: E731
    assert strip(json.loads(flags.read_text())) == strip(once)  # the same maps, tasks and keys
    # the record holds the option: a resume with another one is refused naming it, before any compute
    monkeypatch.setattr(evaluation, "run_arm", lambda *a, **k: pytest.fail("computed before the refusal"))
    cfg.write_text(body.replace("period: 1000", "period: 999"))
    assert cli.main(["eval", "--config", str(cfg), "--out-dir", str(out), "--resume", "--quiet"]) == 2
    assert "arms[1].options.period: stored 1000, requested 999" in capsys.readouterr().err
    for bad, msg in (("{name: lazy-greedy, options: {perod: 2}}", "arm 'once': policy 'lazy-greedy' takes no option(s) ['perod']"),
                     ("{name: lazy-greedy, options: [period, 2]}", "algorithms.once.options must be a mapping"),
                     ("{name: lazy-greedy, options: {period: {a: 1}}}", "option period={'a': 1} is not a string")):
        cfg.write_text(body.replace("{name: lazy-greedy, options: {period: 1000}}", bad))
        assert cli.main(["eval", "--config", str(cfg), "--out-dir", str(tmp_path / "o2"), "--quiet"]) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "o2").exists()
