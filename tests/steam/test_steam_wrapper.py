"""STEAM wrapper: bit-identity when off, no retracing, vmap == loop, validation, update schedule."""

from __future__ import annotations

from functools import partial

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import cost2go, env, runner
from steam_jax.policies.greedy import make_greedy_policy
from steam_jax.steam import SteamConfig, make_params, validate_params, wrap
from steam_jax.types import Observation, Task

from hlo_loops import hoisted_loops  # tests/ helper

N_AGENTS = 10
SIZE = 10
ENV = env.EnvConfig(max_episode_steps=14)


def random_task(seed, n=N_AGENTS, size=SIZE, density=0.2):
    rng = np.random.default_rng(seed)
    while True:
        obst = rng.random((size, size)) < density
        free = np.argwhere(~obst)
        cells = free[rng.choice(len(free), 2 * n, replace=False)]
        starts, goals = cells[:n], cells[n:]
        f = np.asarray(cost2go.distance_fields(jnp.asarray(obst), jnp.asarray(goals, jnp.int32)))
        if np.all(np.isfinite(f[np.arange(n), starts[:, 0], starts[:, 1]])):
            return Task(
                obstacles=jnp.asarray(obst),
                starts=jnp.asarray(starts, jnp.int32),
                goals=jnp.asarray(goals[:, None], jnp.int32),
                map_shape=jnp.array([size, size], jnp.int32),
            )


@pytest.fixture(scope="module")
def tasks():
    return [random_task(s) for s in range(3)]


@pytest.fixture(scope="module")
def greedy():
    return make_greedy_policy(beta=2.0)


def rollout_fn(policy):
    return jax.jit(partial(runner.rollout, ENV, policy, record=True))


def test_all_modules_off_is_bit_identical(tasks, greedy):
    off = wrap(greedy, SteamConfig(spatial=False, temporal=False, emergent=False))
    key = jax.random.PRNGKey(1)
    base = rollout_fn(greedy)(greedy.params, tasks[0], key)
    wrapped = rollout_fn(off)(off.params, tasks[0], key)
    np.testing.assert_array_equal(base.positions, wrapped.positions)
    np.testing.assert_array_equal(base.actions, wrapped.actions)
    for k in base.metrics:
        np.testing.assert_array_equal(base.metrics[k], wrapped.metrics[k])
    # logits too, on an arbitrary observation
    t = tasks[1]
    obs = Observation(
        obstacles=t.obstacles, positions=t.starts, goals=t.goals[:, 0],
        fields=cost2go.distance_fields(t.obstacles, t.goals[:, 0]), active=jnp.ones(N_AGENTS, bool),
        last_actions=jnp.full(N_AGENTS, -1, jnp.int32), step=jnp.int32(0),
    )
    l0, _ = greedy.apply(greedy.params, (), obs, key)
    l1, _ = off.apply(off.params, off.init(off.params, obs, key), obs, key)
    np.testing.assert_array_equal(l0, l1)


def test_no_retracing_and_update_schedule(tasks, greedy):
    cfg = SteamConfig(detect_swaps=True, max_points=32)
    pol = wrap(greedy, cfg)
    apply = jax.jit(chex.assert_max_traces(pol.apply, n=1))
    t = tasks[0]
    st = env.reset(ENV, t)
    fields = cost2go.distance_fields(t.obstacles, st.goals)
    last = jnp.full((N_AGENTS,), -1, jnp.int32)
    obs = runner.observation(st, fields, last)
    pstate = jax.jit(pol.init)(pol.params, obs, jax.random.PRNGKey(0))
    step = jax.jit(partial(env.step, ENV))
    updates = []
    for _ in range(12):
        obs = runner.observation(st, fields, last)
        logits, pstate = apply(pol.params, pstate, obs, jax.random.PRNGKey(0))
        assert np.all(np.isfinite(np.asarray(logits)))
        last = jnp.argmax(logits, axis=-1).astype(jnp.int32)
        st, _ = step(st, last)
        updates.append(int(pstate.diag.num_updates))
    # updates at steps 0, 5, 10
    assert updates == [1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 3, 3]
    assert int(pstate.diag.update_step) == 10 and int(pstate.next_update) == 15


@pytest.fixture(scope="module")
def compiled_rollouts(tasks, greedy):
    """STEAM (swap probes on) over the tasks, compiled once for the tests that read the programs and
    run them: (policy, keys, batched rollout over the tasks, one-episode rollout), each a
    ``jax.stages.Compiled``, with ``record=True``."""
    pol = wrap(greedy, SteamConfig(detect_swaps=True, max_points=32, episode_steps=ENV.max_episode_steps))
    keys = jax.random.split(jax.random.PRNGKey(2), len(tasks))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *tasks)
    batched = jax.jit(partial(runner.batch_rollout, ENV, pol, record=True)).lower(pol.params, batch, keys).compile()
    single = rollout_fn(pol).lower(pol.params, tasks[0], keys[0]).compile()
    return pol, keys, batched, single


@pytest.mark.parametrize("batched", [False, True])
def test_the_update_stays_inside_its_loop_in_the_compiled_program(compiled_rollouts, batched):
    """The update runs only on the steps where an episode is due. Its loops (BFS, relaxation) must stay
    in the body of the at-most-once loop that guards it: XLA's loop-invariant code motion once hoisted
    the parts that read only the observation beside the guard, so the whole update ran every step."""
    program = compiled_rollouts[2 if batched else 3]
    assert hoisted_loops(program.as_text(), "steam_update") == []


def test_vmap_over_episodes_equals_loop(tasks, compiled_rollouts):
    pol, keys, batched, single = compiled_rollouts
    out = batched(pol.params, jax.tree.map(lambda *x: jnp.stack(x), *tasks), keys)
    for b, t in enumerate(tasks):
        o = single(pol.params, t, keys[b])
        np.testing.assert_array_equal(out.positions[b], o.positions)
        np.testing.assert_array_equal(out.actions[b], o.actions)
        np.testing.assert_array_equal(out.policy_state.diag.total_points[b], o.policy_state.diag.total_points)
    # STEAM really acted in these dense episodes (otherwise the test above proves little)
    assert int(np.sum(out.policy_state.diag.total_points)) > 0


def test_batched_episodes_that_finish_early_keep_their_whole_state():
    """Episodes of one batch that finish at different steps, one of them at a step where its update
    is due: the batch's final policy state (held corrected fields included, which the batched loop
    does not select against finished episodes) is each episode's own, leaf for leaf."""
    cfg = env.EnvConfig(on_target="finish", max_episode_steps=40)
    pol = wrap(make_greedy_policy(), SteamConfig(on_target="finish", max_points=32, episode_steps=40))
    ts = [random_task(s, n=6, size=8, density=0.15) for s in range(24)]
    keys = jax.random.split(jax.random.PRNGKey(3), len(ts))
    out = jax.jit(partial(runner.batch_rollout, cfg, pol, chunk=None))(pol.params, jax.tree.map(lambda *x: jnp.stack(x), *ts), keys)
    steps = np.asarray(out.metrics["steps"]).astype(int)
    assert len(set(steps)) > 1 and any(s < 40 and s % 5 == 0 for s in steps), steps
    assert int(np.sum(out.policy_state.diag.total_rerouted)) > 0  # the held fields were corrected
    single = jax.jit(partial(runner.rollout, cfg, pol))
    for b, t in enumerate(ts):
        o = single(pol.params, t, keys[b])
        chex.assert_trees_all_equal(jax.tree.map(lambda x: x[b], out.policy_state), o.policy_state)


def test_params_are_traced_and_vmappable(tasks, greedy):
    pol = wrap(greedy, SteamConfig(spatial=False, temporal=False))
    t = tasks[2]
    obs = Observation(
        obstacles=t.obstacles, positions=t.starts, goals=t.goals[:, 0],
        fields=cost2go.distance_fields(t.obstacles, t.goals[:, 0]), active=jnp.ones(N_AGENTS, bool),
        last_actions=jnp.full(N_AGENTS, -1, jnp.int32), step=jnp.int32(0),
    )
    key = jax.random.PRNGKey(0)
    st = pol.init(pol.params, obs, key)
    alphas = jnp.array([0.0, 0.3, 1.0], jnp.float32)

    def f(a):
        p = {**pol.params, "steam": pol.params["steam"].replace(alpha=a)}
        return pol.apply(p, st, obs, key)[0]

    batched = jax.jit(jax.vmap(f))(alphas)
    for i, a in enumerate(alphas):
        np.testing.assert_allclose(batched[i], jax.jit(f)(a), rtol=1e-6)
    base, _ = greedy.apply(greedy.params, (), obs, key)
    np.testing.assert_array_equal(batched[0], base)  # alpha = 0: emergent adds exactly 0


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"alpha": -0.1}, "alpha"),
        ({"gamma_time": -1.0}, "gamma_time"),
        ({"gamma_dist": -4.0}, "gamma_dist"),
        ({"horizon": 0}, "horizon"),
        ({"max_points": 0}, "max_points"),
        ({"update_interval": 0}, "update_interval"),
        ({"penalty": 0.0}, "penalty"),
        ({"phi_scale": float("nan")}, "phi_scale"),
        ({"window": -1}, "window"),
        ({"temporal_points": "some"}, "temporal_points"),
        ({"horizon": 2.5}, "horizon"),
    ],
)
def test_invalid_hyperparameters_rejected(kwargs, field):
    with pytest.raises(ValueError, match=field):
        SteamConfig(**kwargs)


def test_invalid_params_rejected():
    cfg = SteamConfig()
    with pytest.raises(ValueError, match="alpha"):
        make_params(cfg, alpha=-1.0)
    with pytest.raises(ValueError, match="unknown"):
        make_params(cfg, beta=1.0)
    p = make_params(cfg).replace(gamma_time=jnp.array([1.0, -2.0]))
    with pytest.raises(ValueError, match="gamma_time"):
        validate_params(p)
    validate_params(make_params(cfg))
    with pytest.raises(ValueError, match="SteamConfig"):
        wrap(make_greedy_policy(), {"alpha": 0.3})
