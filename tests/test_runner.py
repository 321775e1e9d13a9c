"""Runner: whole episodes as one jitted loop; vmap == loop; no retracing; padding changes nothing."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import cost2go, env, runner
from steam_jax.evaluation import stack_tasks
from steam_jax.policies.base import select_actions
from steam_jax.policies.greedy import make_greedy_policy
from steam_jax.types import Task

CFG = env.EnvConfig(collision_system="soft", on_target="nothing", max_episode_steps=24, obs_radius=5)


def _task(obst, starts, goals):
    obst = np.asarray(obst, bool)
    return Task(
        obstacles=jnp.asarray(obst),
        starts=jnp.asarray(starts, jnp.int32),
        goals=jnp.asarray(goals, jnp.int32)[:, None, :],
        map_shape=jnp.asarray(obst.shape, jnp.int32),
    )


def _random_task(rng, h, w, n, density=0.2):
    # open border ring keeps the component connected enough; pick starts/goals in the largest component
    obst = rng.random((h, w)) < density
    d = np.asarray(cost2go.distance_fields(jnp.asarray(obst), jnp.asarray([np.argwhere(~obst)[0]])))[0]
    comp = np.argwhere(np.isfinite(d))
    idx = rng.choice(len(comp), size=2 * n, replace=False)
    return _task(obst, comp[idx[:n]], comp[idx[n:]])


@pytest.fixture(scope="module")
def greedy():
    return make_greedy_policy()


def test_independent_agents_hand_computed_metrics(greedy):
    # 2 agents on an open 5x6 grid, disjoint straight routes of length 4 and 2: no interaction.
    obst = np.zeros((5, 6), bool)
    t = _task(obst, [[0, 0], [4, 5]], [[0, 4], [4, 3]])
    out = jax.jit(lambda p, t, k: runner.rollout(CFG, greedy, p, t, k, record=True))(greedy.params, t, jax.random.PRNGKey(0))
    m = {k: float(v) for k, v in out.metrics.items()}
    assert m["CSR"] == 1.0 and m["ISR"] == 1.0
    assert m["SoC"] == 6.0 and m["makespan"] == 4.0  # arrivals after 4 and 2 steps
    assert m["steps"] == 4.0  # on_target=nothing ends when all are on goal at once
    pos = np.asarray(out.positions)
    assert pos.shape == (CFG.max_episode_steps + 1, 2, 2)
    assert [tuple(p) for p in pos[:5, 0]] == [(0, 0), (0, 1), (0, 2), (0, 3), (0, 4)]
    assert np.all(pos[4:] == pos[4])  # rows after the end repeat the final positions
    acts = np.asarray(out.actions)
    assert list(acts[:4, 0]) == [4, 4, 4, 4] and np.all(acts[4:] == -1)


def test_trajectory_equals_manual_stepping(greedy):
    rng = np.random.default_rng(1)
    t = _random_task(rng, 10, 10, 12)
    out = runner.rollout(CFG, greedy, greedy.params, t, jax.random.PRNGKey(3), record=True)
    state = env.reset(CFG, t)
    fields = cost2go.distance_fields(state.obstacles, state.goals)
    last = jnp.full((12,), -1, jnp.int32)
    for k in range(int(out.metrics["steps"])):
        obs = runner.observation(state, fields, last)
        logits, _ = greedy.apply(greedy.params, (), obs, None)
        a = select_actions(logits, None, "argmax")
        np.testing.assert_array_equal(np.asarray(a), np.asarray(out.actions[k]))
        state, _ = env.step(CFG, state, a)
        np.testing.assert_array_equal(np.asarray(state.positions), np.asarray(out.positions[k + 1]))
        last = a


def test_vmap_equals_loop_and_no_retracing(greedy):
    rng = np.random.default_rng(2)
    tasks = [_random_task(rng, 9, 11, 10) for _ in range(4)]
    batch = stack_tasks(tasks)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def run(p, t, k):
        return runner.batch_rollout(CFG, greedy, p, t, k)

    chex.clear_trace_counter()
    out = run(greedy.params, batch, keys)
    out2 = run(greedy.params, stack_tasks(tasks[::-1]), keys)  # new data, same shapes: no retrace
    for i, t in enumerate(tasks):
        single = runner.rollout(CFG, greedy, greedy.params, t, keys[i])
        for k in ("CSR", "ISR", "SoC", "makespan", "steps", "agent_density"):
            np.testing.assert_allclose(float(out.metrics[k][i]), float(single.metrics[k]), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(out2.metrics["SoC"]), np.asarray(out.metrics["SoC"])[::-1])


def test_padding_changes_nothing(greedy):
    rng = np.random.default_rng(4)
    t = _random_task(rng, 8, 9, 8)
    padded = stack_tasks([t], shape=(13, 15))
    a = runner.rollout(CFG, greedy, greedy.params, t, jax.random.PRNGKey(0), record=True)
    b = runner.batch_rollout(CFG, greedy, greedy.params, padded, jax.random.PRNGKey(0)[None], record=True)
    np.testing.assert_array_equal(np.asarray(a.positions), np.asarray(b.positions[0]))
    for k in a.metrics:
        np.testing.assert_allclose(float(a.metrics[k]), float(b.metrics[k][0]), rtol=1e-6)


def test_sweep_rollout_over_params(greedy):
    rng = np.random.default_rng(5)
    batch = stack_tasks([_random_task(rng, 8, 8, 6) for _ in range(2)])
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    grid = {"beta": jnp.asarray([1.0, 2.0, 3.0])}
    out = jax.jit(lambda g, t, k: runner.sweep_rollout(CFG, greedy, g, t, k))(grid, batch, keys)
    assert out.metrics["SoC"].shape == (3, 2)
    # argmax of beta * drop does not depend on beta > 0
    np.testing.assert_array_equal(np.asarray(out.metrics["SoC"][0]), np.asarray(out.metrics["SoC"][2]))


def _assert_same_outputs(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_chunked_batch_equals_the_whole_batch():
    """Chunks (the last one padded) run the same episodes: every output of greedy + STEAM, the
    trajectories and STEAM's state included, equals the unchunked batch bit for bit. STEAM's temporal
    module alone: a policy state that changes along the episode, in the smallest STEAM program."""
    from steam_jax.steam import SteamConfig, wrap

    rng = np.random.default_rng(6)
    batch = stack_tasks([_random_task(rng, 9, 9, 10) for _ in range(5)])
    keys = jax.random.split(jax.random.PRNGKey(2), 5)
    # emergent off: its float logit sum can round differently with the lanes' layout (see the docs)
    pol = wrap(make_greedy_policy(), SteamConfig(episode_steps=CFG.max_episode_steps, spatial=False, emergent=False))
    run = jax.jit(lambda p, t, k, c: runner.batch_rollout(CFG, pol, p, t, k, record=True, chunk=c), static_argnums=3)
    whole = run(pol.params, batch, keys, None)
    assert float(jnp.sum(whole.metrics["steps"])) > 0
    assert int(jnp.sum(whole.policy_state.diag.total_delayed)) > 0  # STEAM's state did change
    _assert_same_outputs(run(pol.params, batch, keys, 4), whole)  # 2 balanced chunks of 3, one padded


def test_chunked_sweep_equals_the_whole_sweep():
    from steam_jax import sweep
    from steam_jax.steam import SteamConfig, wrap

    rng = np.random.default_rng(7)
    batch = stack_tasks([_random_task(rng, 8, 8, 8) for _ in range(3)])
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    # the temporal module alone, as in the batch test above: the grid's settings change its delays
    pol = wrap(make_greedy_policy(), SteamConfig(episode_steps=CFG.max_episode_steps, spatial=False, emergent=False))
    grid = sweep.make_param_grid(pol.params, {"gamma_time": [1.0, 8.0], "gamma_dist": [0.5, 16.0]})[0]
    run = jax.jit(lambda g, t, k, c: runner.sweep_rollout(CFG, pol, g, t, k, chunk=c), static_argnums=3)
    whole = run(grid, batch, keys, None)
    assert whole.metrics["SoC"].shape == (4, 3)
    assert int(jnp.sum(whole.policy_state.diag.total_delayed)) > 0
    assert len({tuple(np.asarray(whole.metrics["SoC"][p])) for p in range(4)}) > 1  # the settings differ
    _assert_same_outputs(run(grid, batch, keys, 2), whole)


def test_resolve_chunk():
    # 'auto' on a CPU: the largest power of two of episodes within the byte budget, lanes included
    per_episode = 4 * 10 * 9 * 9
    fit = runner.AUTO_CHUNK_BYTES // per_episode
    want = 1 << (fit.bit_length() - 1)
    assert runner.resolve_chunk("auto", 1, 10 * want, 10, (9, 9)) == want
    assert runner.resolve_chunk("auto", 4, 10 * want, 10, (9, 9)) == want // 4
    assert runner.resolve_chunk("auto", 1, want, 10, (9, 9)) is None  # the batch fits: one chunk
    assert runner.resolve_chunk(None, 1, 10**6, 10, (9, 9)) is None
    assert runner.resolve_chunk(3, 1, 10, 10, (9, 9)) == 3
    for bad in (0, -2, 1.5, True, "big"):
        with pytest.raises(ValueError, match="chunk must be"):
            runner.resolve_chunk(bad, 1, 10, 10, (9, 9))


def test_lifelong_batch_refreshes_fields_only_inside_the_guard(greedy):
    """Lifelong (restart) episodes recompute the cost-to-go cache after arrivals; batched, the BFS stays
    guarded in the compiled program and the batch equals the episodes run one by one."""
    from hlo_loops import hoisted_loops  # tests/ helper
    from steam_jax import tasks as tasks_lib

    cfg = env.EnvConfig(on_target="restart", max_episode_steps=12)
    rng = np.random.default_rng(5)
    tasks = [tasks_lib.sample_task(jax.random.PRNGKey(i), rng.random((8, 8)) < 0.15, 5, num_goals=3) for i in range(2)]
    batch, keys = stack_tasks(tasks), jax.random.split(jax.random.PRNGKey(0), 2)
    fn = jax.jit(lambda p, t, k: runner.batch_rollout(cfg, greedy, p, t, k).metrics)
    out = fn(greedy.params, batch, keys)
    for i, t in enumerate(tasks):
        one = runner.rollout(cfg, greedy, greedy.params, t, keys[i]).metrics
        for k in one:  # float means may round differently batched
            np.testing.assert_allclose(np.asarray(out[k][i]), np.asarray(one[k]), rtol=1e-6)
    assert hoisted_loops(fn.lower(greedy.params, batch, keys).compile().as_text(), "refresh_fields") == []
