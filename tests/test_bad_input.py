"""Bad input a new user can give the public entry points is refused with a ValueError that names the
problem, before anything is compiled (traced hyper-parameters are checked on the host, where they
enter: ``evaluate``, sweeps, the rollout functions called outside jit)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import cli, env, evaluation, maps, runner, steam, sweep, tasks
from steam_jax.policies.greedy import make_greedy_policy
from steam_jax.types import Task

CFG = env.EnvConfig(max_episode_steps=8)


@pytest.fixture(scope="module")
def task():
    grid = maps.parse_map(maps.random_map(1, 6, 6, 0.2)).obstacles
    return tasks.sample_task(jax.random.PRNGKey(0), grid, 3)


@pytest.fixture
def no_compile(monkeypatch):
    """Tracing a rollout's loop (hence compiling or running it) fails the test: the refusal must come first."""
    def boom(*a, **k):
        raise AssertionError("compiled before the refusal")

    monkeypatch.setattr(runner.lax, "while_loop", boom)


def test_float_actions_are_refused_not_truncated(task):
    state = env.reset(CFG, task)
    with pytest.raises(ValueError, match="integers.*float32"):
        env.step(CFG, state, jnp.asarray([1.7, 0.0, 4.0]))
    with pytest.raises(ValueError, match="integers"):  # the dtype is static, so jit refuses it too
        jax.jit(lambda s, a: env.step(CFG, s, a))(state, jnp.asarray([1.0, 0.0, 4.0]))
    with pytest.raises(ValueError, match="integers"):
        env.scan_actions(CFG, task, np.zeros((2, 3), np.float64))
    env.step(CFG, state, [1, 0, 4])  # Python / numpy integers stay fine


def test_actions_of_another_shape_are_refused_not_broadcast(task):
    state = env.reset(CFG, task)  # 3 agents
    for bad in ([0, 1], 2, [[0, 1, 2]]):
        with pytest.raises(ValueError, match=r"actions must have shape \(N,\) = \(3,\)"):
            env.step(CFG, state, jnp.asarray(bad, jnp.int32))
    with pytest.raises(ValueError, match="one per agent"):  # the shape is static, so jit refuses it too
        jax.jit(lambda s, a: env.step(CFG, s, a))(state, jnp.zeros((4,), jnp.int32))


def test_rollout_refuses_a_hand_built_task_with_a_goal_on_a_wall(no_compile):
    obst = np.zeros((3, 3), bool)
    obst[1, 1] = True
    bad = Task(obstacles=jnp.asarray(obst), starts=jnp.asarray([[0, 0], [2, 2]], jnp.int32),
               goals=jnp.asarray([[[1, 1]], [[0, 2]]], jnp.int32), map_shape=jnp.asarray([3, 3], jnp.int32))
    greedy = make_greedy_policy()
    with pytest.raises(ValueError, match="goals has cells on obstacles"):
        runner.rollout(CFG, greedy, greedy.params, bad, jax.random.PRNGKey(0))
    batch = tasks.batch_tasks([bad, bad])
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    with pytest.raises(ValueError, match="episode 0 of the batch: task.goals has cells on obstacles"):
        runner.batch_rollout(CFG, greedy, greedy.params, batch, keys)
    with pytest.raises(ValueError, match="episode 0 of the batch"):
        runner.make_batch_rollout_fn(CFG, greedy)(greedy.params, batch, keys)


def test_negative_steam_params_are_refused_where_they_enter(task, no_compile):
    pol = steam.wrap(make_greedy_policy(), steam.SteamConfig(episode_steps=CFG.max_episode_steps))
    bad = {**pol.params, "steam": pol.params["steam"].replace(alpha=jnp.float32(-1.0))}
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="STEAM param alpha must be finite and >= 0"):
        runner.rollout(CFG, pol, bad, task, key)
    batch, keys = tasks.batch_tasks([task, task]), jax.random.split(key, 2)
    with pytest.raises(ValueError, match="alpha"):
        runner.make_batch_rollout_fn(CFG, pol)(bad, batch, keys)
    specs = evaluation.make_specs({"m": maps.random_map(1, 6, 6, 0.2)}, [3], [0])
    with pytest.raises(ValueError, match="alpha"):
        evaluation.evaluate_policy(CFG, pol, bad, specs, algorithm="x", progress=False)
    grid, labels, _ = sweep.make_param_grid(bad, {"gamma_time": [0.0, 4.0]})  # alpha rides along unswept
    with pytest.raises(ValueError, match="alpha"):
        evaluation.evaluate_policy(CFG, pol, grid, specs, algorithm="x", sweep_labels=labels, progress=False)
    with pytest.raises(ValueError, match="alpha"):
        runner.sweep_rollout(CFG, pol, grid, batch, keys)
    cost = {**pol.params, "steam": pol.params["steam"].replace(conflict_cost=jnp.float32(-2.0))}
    with pytest.raises(ValueError, match="STEAM param conflict_cost must be finite and >= 0"):
        runner.rollout(CFG, pol, cost, task, key)
    with pytest.raises(ValueError, match="SteamConfig.conflict_cost must be >= 0"):
        steam.SteamConfig(conflict_cost=-2.0)
    with pytest.raises(ValueError, match="SteamConfig.reroute_check must be a bool"):
        steam.SteamConfig(reroute_check=1)


def test_steam_flags_are_validated_without_steam(monkeypatch, capsys):
    def boom(*a, **k):
        raise AssertionError("evaluated before the refusal")

    monkeypatch.setattr(evaluation, "evaluate", boom)
    small = ["--generator", "random", "--size", "8", "--num-maps", "1", "--agents", "2", "--quiet"]
    assert cli.main(["eval", *small, "--steam-alpha", "-1"]) == 2
    assert "SteamConfig.alpha must be >= 0" in capsys.readouterr().err
    assert cli.main(["eval", *small, "--steam-conflict-cost", "-1"]) == 2
    assert "SteamConfig.conflict_cost must be >= 0" in capsys.readouterr().err
    assert cli.main(["render", *small, "--steam-interval", "0", "--out", "x.svg"]) == 2
    assert "update_interval" in capsys.readouterr().err


def test_steam_built_for_another_episode_length_is_refused(task, no_compile):
    pol = steam.wrap(make_greedy_policy(), steam.SteamConfig())  # horizon 'full' for 128-step episodes
    assert pol.episode_steps == 128
    with pytest.raises(ValueError, match=r"built for episodes of 128 steps.*max_episode_steps=8.*episode_steps=8"):
        runner.rollout(CFG, pol, pol.params, task, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="built for episodes of 128 steps"):  # a static check: jit refuses it too
        jax.jit(lambda p, t, k: runner.rollout(CFG, pol, p, t, k))(pol.params, task, jax.random.PRNGKey(0))
    specs = evaluation.make_specs({"m": maps.random_map(1, 6, 6, 0.2)}, [3], [0])
    with pytest.raises(ValueError, match="built for episodes of 128 steps"):
        evaluation.evaluate_policy(CFG, pol, pol.params, specs, algorithm="x", progress=False)
    # an int horizon, or STEAM without prediction (emergent only), does not depend on the episode length
    for cfg in (steam.SteamConfig(horizon=6), steam.SteamConfig(spatial=False, temporal=False)):
        assert steam.wrap(make_greedy_policy(), cfg).episode_steps is None
    # build_arm matches it to the env, as the CLI does
    arm = evaluation.build_arm(evaluation.Arm("g", "greedy", steam=steam.SteamConfig()), CFG).policy
    assert arm.episode_steps == CFG.max_episode_steps


def test_mismatched_batch_sizes_name_the_sizes(task, no_compile):
    greedy = make_greedy_policy()
    batch = tasks.batch_tasks([task, task, task])
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    with pytest.raises(ValueError, match="batch sizes differ: tasks.obstacles 3, .* keys 2"):
        runner.batch_rollout(CFG, greedy, greedy.params, batch, keys)
    with pytest.raises(ValueError, match="batch sizes differ"):  # shapes are static: under jit too
        jax.jit(lambda p, t, k: runner.batch_rollout(CFG, greedy, p, t, k))(greedy.params, batch, keys)
    with pytest.raises(ValueError, match=r"params\['beta'\] 2"):  # per-episode params
        runner.batch_rollout(CFG, greedy, {"beta": jnp.ones((2,))}, batch, jax.random.split(keys[0], 3),
                             params_axis=0)
    with pytest.raises(ValueError, match="leading axis P"):
        runner.sweep_rollout(CFG, greedy, {"beta": jnp.float32(2.0)}, batch, jax.random.split(keys[0], 3))


def test_keys_of_the_wrong_shape_name_the_expected_shape(task, no_compile):
    greedy = make_greedy_policy()
    batch = tasks.batch_tasks([task, task])
    with pytest.raises(ValueError, match=r"keys must be \(B, 2\) raw PRNG keys.*\(2, 3\)"):
        runner.batch_rollout(CFG, greedy, greedy.params, batch, jnp.zeros((2, 3), jnp.uint32))
    with pytest.raises(ValueError, match=r"key must be one raw PRNG key of shape \(2,\).*\(2, 2\)"):
        runner.rollout(CFG, greedy, greedy.params, task, jax.random.split(jax.random.PRNGKey(0), 2))
    typed = jax.random.split(jax.random.key(0), 2)  # new-style typed keys pass the check
    assert runner.check_batch(batch, typed) == 2
