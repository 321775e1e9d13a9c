"""Action protocol: each policy declares how it acts by default (MAPF-GPT samples at temperature 1, as
the official inference does; greedy and the LaCAM replay take the argmax), wrappers keep the wrapped
policy's default, every entry point uses it unless told otherwise, and results record the mode used."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from steam_jax import eval_config, evaluation, maps, runner
from steam_jax.env import EnvConfig
from steam_jax.policies.base import Policy, resolve_action_mode, stateless_init
from steam_jax.policies.registry import make_policy

CFG = EnvConfig("soft", "nothing", 12, 5)
MAP = maps.random_map(3, 9, 9, 0.2)


@pytest.fixture(scope="module")
def gpt(tiny_checkpoint):
    return make_policy("mapf-gpt", checkpoint=str(tiny_checkpoint))


def test_default_mode_per_policy(gpt):
    from steam_jax import steam
    from steam_jax.shields import filtered_policy, make_filters

    assert gpt.default_action_mode == "sample"
    assert make_policy("greedy").default_action_mode == "argmax"
    assert make_policy("lacam").default_action_mode == "argmax"
    # wrappers keep the wrapped policy's default
    assert steam.wrap(gpt, steam.SteamConfig()).default_action_mode == "sample"
    assert steam.wrap(make_policy("greedy"), steam.SteamConfig()).default_action_mode == "argmax"
    assert filtered_policy(gpt, make_filters("cs-pibt")).default_action_mode == "sample"
    assert filtered_policy(gpt, make_filters("cs-pibt"), mode="argmax").default_action_mode == "argmax"
    assert resolve_action_mode(gpt, None) == "sample" and resolve_action_mode(gpt, "argmax") == "argmax"
    with pytest.raises(ValueError, match="default_action_mode"):
        Policy(init=stateless_init, apply=lambda *a: None, default_action_mode="greedy")
    with pytest.raises(ValueError, match="unknown action selection mode 'top-k'"):
        resolve_action_mode(gpt, "top-k")


def _sampling_greedy():
    """Greedy with a sampling default: compiles in a second (MAPF-GPT takes many), same protocol."""
    return dataclasses.replace(make_policy("greedy"), default_action_mode="sample")


def _actions(policy, mode):
    task = evaluation.task_for_spec(evaluation.EpisodeSpec("m", MAP, 4, 0), CFG)
    fn = jax.jit(lambda p, t, k: runner.rollout(CFG, policy, p, t, k, record=True, action_mode=mode))
    return np.asarray(fn(policy.params, task, jax.random.PRNGKey(7)).actions)


def test_runner_uses_the_policy_default():
    """The default is what is computed, not only what is recorded: the rollout without a mode takes
    exactly the sampled actions, and they differ from the argmax ones."""
    pol = _sampling_greedy()
    default = _actions(pol, None)
    np.testing.assert_array_equal(default, _actions(pol, "sample"))
    assert (default != _actions(pol, "argmax")).any()


def test_evaluate_records_the_mode_and_override_wins():
    pol = _sampling_greedy()
    specs = evaluation.make_specs({"m": MAP}, [4], [0, 1])
    kw = dict(algorithm="g", progress=False, chunk_size=2)
    default = evaluation.evaluate_policy(CFG, pol, pol.params, specs, temperature=2.0, **kw)
    argmax = evaluation.evaluate_policy(CFG, pol, pol.params, specs, action_mode="argmax", **kw)
    assert [r["action_mode"] for r in default] == ["sample"] * 2
    assert [r["temperature"] for r in default] == [2.0] * 2
    assert [r["action_mode"] for r in argmax] == ["argmax"] * 2 and "temperature" not in argmax[0]
    moves = lambda rs: [r["metrics"]["moves"] for r in rs]  # noqa: E731
    assert moves(default) != moves(argmax)


def test_config_action_mode_defaults_to_the_policy():
    base = {"environment": {"num_agents": 4}}
    cfg = eval_config.parse_config({**base, "algorithms": {"g": {"name": "mapf-gpt"}, "a": {"name": "mapf-gpt", "action_mode": "argmax"}}})
    assert [a.action_mode for a in cfg.algorithms] == [None, "argmax"]
    with pytest.raises(ValueError, match="algorithms.g.action_mode must be 'argmax' or 'sample'"):
        eval_config.parse_config({**base, "algorithms": {"g": {"name": "greedy", "action_mode": "greedy"}}})
