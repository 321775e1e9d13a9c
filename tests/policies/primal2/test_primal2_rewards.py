"""PRIMAL2's reward as episode metrics (``primal2_reward``, ``primal2_reward_stale``): hand-computed scenes.

Per agent and step (docs/primal2.md, "Reward metrics"): move onto the goal +4.7, other move -0.3, no
move (wait, blocked, wall / map edge) -2.3; a finished agent adds nothing (plain) or its last reward
(stale) on every remaining step. The metrics are the per-agent episode sums averaged over agents.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import env, evaluation, runner
from steam_jax.policies.base import Policy, stateless_init
from steam_jax.policies.greedy import make_greedy_policy
from steam_jax.policies.primal2.rewards import primal2_reward_accumulator, primal2_step_rewards
from steam_jax.types import Task

W, U, D, L, R = 0, 1, 2, 3, 4  # POGEMA actions


def _task(rows, starts, goals):
    obst = np.array([[c == "#" for c in r] for r in rows])
    return Task(obstacles=jnp.asarray(obst), starts=jnp.asarray(starts, jnp.int32),
                goals=jnp.asarray(goals, jnp.int32)[:, None, :], map_shape=jnp.asarray(obst.shape, jnp.int32))


def _scripted(actions):
    """A policy that replays ``actions[t]`` (T, N) and waits afterwards."""
    acts = jnp.asarray(actions, jnp.int32)

    def apply(params, state, obs, key):
        t = jnp.minimum(obs.step, acts.shape[0] - 1)
        a = jnp.where(obs.step < acts.shape[0], acts[t], 0)
        return 100.0 * jax.nn.one_hot(a, 5), state

    return Policy(init=stateless_init, apply=apply, params={}, name="scripted")


def _run(cfg, task, actions):
    out = runner.rollout(cfg, _scripted(actions), {}, task, jax.random.PRNGKey(0),
                         accumulators=(primal2_reward_accumulator(),))
    return {k: float(v) for k, v in out.metrics.items()}, out


# "....."
# ".#..."   agent 0: (0,0) -> (0,3); agent 1: (1,4) -> (1,2)
ROWS = [".....", ".#..."]
TASK_A = _task(ROWS, [[0, 0], [1, 4]], [[0, 3], [1, 2]])


def test_finish_all_arrive():
    # t0: a0 up (off the map) -2.3, a1 wait -2.3; t1: a0 right -0.3, a1 left -0.3;
    # t2: a0 right -0.3, a1 left onto its goal +4.7 (finishes); t3: a0 right onto its goal +4.7 -> done.
    cfg = env.EnvConfig("soft", "finish", 16)
    m, _ = _run(cfg, TASK_A, [[U, W], [R, L], [R, L], [R, W]])
    assert m["steps"] == 4 and m["CSR"] == 1.0
    a0, a1 = -2.3 - 0.3 - 0.3 + 4.7, -2.3 - 0.3 + 4.7
    assert m["primal2_reward"] == pytest.approx((a0 + a1) / 2, abs=1e-5)
    assert m["primal2_reward_stale"] == pytest.approx((a0 + a1 + 4.7) / 2, abs=1e-5)  # a1 repeats +4.7 at t3


def test_finish_truncated_and_wall_bump():
    # a0 never reaches its goal; T = 6.
    # t0: a0 right -0.3 ; a1 left -0.3       t1: a0 down into the '#' at (1,1) -2.3 ; a1 left onto goal +4.7
    # t2..t5: a0 wait -2.3 x 4 ; a1 finished: plain 0, stale +4.7 x 4
    cfg = env.EnvConfig("soft", "finish", 6)
    m, _ = _run(cfg, TASK_A, [[R, L], [D, L], [W, W], [W, W], [W, W], [W, W]])
    assert m["steps"] == 6 and m["CSR"] == 0.0 and m["ISR"] == 0.5
    a0 = -0.3 - 2.3 - 4 * 2.3
    a1 = -0.3 + 4.7
    assert m["primal2_reward"] == pytest.approx((a0 + a1) / 2, abs=1e-5)
    assert m["primal2_reward_stale"] == pytest.approx((a0 + a1 + 4 * 4.7) / 2, abs=1e-5)


def test_nothing_blocked_wait_on_goal_and_leaving():
    # "...." a0: (0,0) -> (0,1); a1: (0,2) -> (0,3); T = 4
    # t0: a0 right onto goal +4.7 ; a1 left to (0,1): vertex conflict, a0 (lower id) wins -> blocked -2.3
    # t1: a0 waits on its goal -2.3 ; a1 left into the staying a0 -> blocked -2.3
    # t2: a0 left off its goal -0.3 ; a1 right onto its goal +4.7
    # t3: a0 right onto its goal again +4.7 ; a1 waits on its goal -2.3 -> all on goal, done
    task = _task(["...."], [[0, 0], [0, 2]], [[0, 1], [0, 3]])
    cfg = env.EnvConfig("soft", "nothing", 8)
    m, out = _run(cfg, task, [[R, L], [W, L], [L, R], [R, W]])
    assert m["steps"] == 4 and m["CSR"] == 1.0 and m["blocked"] == 2
    a0 = 4.7 - 2.3 - 0.3 + 4.7
    a1 = -2.3 - 2.3 + 4.7 - 2.3
    assert m["primal2_reward"] == pytest.approx((a0 + a1) / 2, abs=1e-5)
    # nobody is ever removed under 'nothing', so the stale variant is the plain sum
    assert m["primal2_reward_stale"] == m["primal2_reward"]


def test_step_rewards_table():
    moved = jnp.array([True, True, False, False, True])
    arrived = jnp.array([True, False, False, True, True])
    active = jnp.array([True, True, True, True, False])
    last = jnp.array([0.0, 0.0, 0.0, 0.0, 4.7])
    plain, stale, new_last = primal2_step_rewards(moved, arrived, active, jnp.bool_(True), last)
    np.testing.assert_allclose(plain, [4.7, -0.3, -2.3, -2.3, 0.0], atol=1e-6)
    np.testing.assert_allclose(stale, [4.7, -0.3, -2.3, -2.3, 4.7], atol=1e-6)
    np.testing.assert_allclose(new_last, [4.7, -0.3, -2.3, -2.3, 4.7], atol=1e-6)
    plain, stale, _ = primal2_step_rewards(moved, arrived, active, jnp.bool_(False), last)
    assert not np.any(np.asarray(plain)) and not np.any(np.asarray(stale))  # nothing after the end


def test_stale_minus_plain_is_arrival_repeats_in_batched_eval():
    """On pogema tasks (start != goal, so every arrival is a move onto the goal, last reward +4.7):
    stale - plain = 4.7 / N * sum over arrived agents of (T - 1 - arrival step), per episode of a batch."""
    cfg = env.EnvConfig("soft", "finish", 24)
    grid = "\n".join(["........", "..#..#..", "........", ".#....#.", "........", "..#..#.."])
    specs = evaluation.make_specs({"m": grid}, [6], [0, 1, 2])
    tasks = evaluation.stack_tasks([evaluation.task_for_spec(s, cfg) for s in specs])
    pol = make_greedy_policy()
    out = runner.make_batch_rollout_fn(cfg, pol, accumulators=(primal2_reward_accumulator(),))(
        pol.params, tasks, jax.random.split(jax.random.PRNGKey(1), 3))
    arr = np.asarray(out.final_state.arrived_step)
    steps = np.asarray(out.metrics["steps"])
    assert (arr >= 0).any()
    rep = np.where(arr >= 0, steps[:, None] - 1 - arr, 0).sum(1) * 4.7 / 6
    np.testing.assert_allclose(np.asarray(out.metrics["primal2_reward_stale"]) - np.asarray(out.metrics["primal2_reward"]),
                               rep, atol=1e-4)
