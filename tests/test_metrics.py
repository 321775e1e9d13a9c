"""steam_jax.metrics: hand-computed pogema metrics (with its quirks) and the local agent density."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import env as E
from steam_jax import metrics as M
from steam_jax.types import Task

W, U, D, L, R = 0, 1, 2, 3, 4
MAP = "......\n......\n......"  # 3 x 6, no obstacles


def _task(starts, goals):
    return Task(obstacles=np.zeros((3, 6), bool), starts=np.asarray(starts, np.int32),
                goals=np.asarray(goals, np.int32)[:, None, :], map_shape=np.asarray((3, 6), np.int32))


def _metrics(on_target, starts, goals, actions, t_max):
    cfg = E.EnvConfig(collision_system="soft", on_target=on_target, max_episode_steps=t_max)
    final, _ = jax.jit(E.scan_actions, static_argnums=0)(cfg, _task(starts, goals),
                                                          np.asarray(actions, np.int32))
    return {k: float(v) for k, v in M.episode_metrics(cfg, final).items()}, final


def _pogema_metrics(on_target, starts, goals, actions, t_max):
    pytest.importorskip("pogema")
    from pogema import GridConfig

    from steam_jax import pogema_bridge as B

    warnings.filterwarnings("ignore")
    gc = GridConfig(map=MAP, agents_xy=[list(s) for s in starts], targets_xy=[list(g) for g in goals],
                    on_target=on_target, collision_system="soft", max_episode_steps=t_max, obs_radius=2)
    return B.replay_in_pogema(gc, np.asarray(actions))["metrics"]


CASES = {
    # nothing: arrivals after 3 and 5 steps -> SoC 8, makespan 5, episode ends at once (all on goal)
    "nothing_3_5": ("nothing", [(0, 0), (2, 0)], [(0, 3), (2, 5)],
                    [[R, R]] * 3 + [[W, R]] * 2 + [[W, W]] * 3, 8,
                    dict(ISR=1.0, CSR=1.0, ep_length=5.0, SoC=8.0, makespan=5.0)),
    # quirk: agent 0 on goal from step 1, leaves it on the truncation step -> keeps s = 1;
    # agent 1 never arrives -> s = T - 1 = 3; ISR/CSR measured on the last step
    "nothing_leave_on_last_step": ("nothing", [(0, 0), (2, 0)], [(0, 2), (2, 5)],
                                   [[R, W], [R, W], [W, W], [L, W]], 4,
                                   dict(ISR=0.0, CSR=0.0, ep_length=4.0, SoC=6.0, makespan=4.0)),
    # leave at T-2, come back at T-1: the streak running at T-2 is broken -> s = T - 1
    "nothing_leave_and_return": ("nothing", [(0, 0), (2, 0)], [(0, 2), (2, 5)],
                                 [[R, W], [R, W], [L, W], [R, W]], 4,
                                 dict(ISR=0.5, CSR=0.0, ep_length=4.0, SoC=8.0, makespan=4.0)),
    # finish: agent 0 arrives at step 2, agent 1 never: ep_length = (2 + 5) / 2 + 1
    "finish_half": ("finish", [(0, 0), (2, 0)], [(0, 3), (2, 5)], [[R, W]] * 6, 6,
                    dict(ISR=0.5, CSR=0.0, ep_length=4.5)),
    "finish_all": ("finish", [(0, 0), (2, 0)], [(0, 1), (2, 2)], [[R, R]] * 6, 6,
                   dict(ISR=1.0, CSR=1.0, ep_length=1.5)),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_hand_computed_metrics(name):
    on_target, starts, goals, actions, t_max, expect = CASES[name]
    got, final = _metrics(on_target, starts, goals, actions, t_max)
    assert bool(final.done)
    assert got == pytest.approx(expect)


@pytest.mark.parametrize("name", sorted(CASES))
def test_hand_cases_agree_with_pogema(name):
    on_target, starts, goals, actions, t_max, expect = CASES[name]
    assert _pogema_metrics(on_target, starts, goals, actions, t_max) == pytest.approx(expect)


def test_restart_throughput():
    goals = np.array([[(0, 1), (0, 0), (0, 1), (0, 0)], [(2, 5), (2, 4), (2, 3), (2, 2)]], np.int32)
    task = Task(obstacles=np.zeros((3, 6), bool), starts=np.asarray([(0, 0), (2, 0)], np.int32), goals=goals,
                map_shape=np.asarray((3, 6), np.int32))
    cfg = E.EnvConfig(on_target="restart", max_episode_steps=5)
    final, _ = E.scan_actions(cfg, task, np.asarray([[R, W], [L, W], [R, W], [W, W], [W, W]], np.int32))
    m = M.episode_metrics(cfg, final)
    assert set(m) == {"avg_throughput"}
    assert float(m["avg_throughput"]) == pytest.approx(3 / 5)
    assert np.asarray(final.num_arrivals).tolist() == [3, 0]


def test_metric_keys_are_pogemas():
    for ot, keys in M.METRIC_KEYS.items():
        cfg = E.EnvConfig(on_target=ot, max_episode_steps=2)
        task = _task([(0, 0)], [(0, 1)])
        if ot == "restart":
            task = task.replace(goals=np.asarray([[(0, 1), (0, 2)]], np.int32))
        final, _ = E.scan_actions(cfg, task, np.zeros((2, 1), np.int32))
        assert tuple(M.episode_metrics(cfg, final)) == keys


def _state(positions, active=None):
    n = len(positions)
    task = Task(obstacles=np.zeros((12, 12), bool), starts=np.asarray(positions, np.int32),
                goals=np.zeros((n, 1, 2), np.int32), map_shape=np.asarray((12, 12), np.int32))
    st = E.reset(E.EnvConfig(), task)
    if active is not None:
        st = st.replace(active=jnp.asarray(active))
    return st


def test_local_agent_density_hand_computed():
    st = _state([(0, 0), (2, 2), (5, 5), (0, 3)])
    # r = 2: 0 sees 1 (Chebyshev 2); 1 sees 0 and 3 (|dc| = 1, |dr| = 2); 2 sees none; 3 sees 1
    assert float(M.local_agent_density(st, 2)) == pytest.approx((1 + 2 + 0 + 1) / 3 / 4)
    # r = 3: 0 sees 1, 3; 1 sees 0, 2, 3; 2 sees 1; 3 sees 0, 1
    assert float(M.local_agent_density(st, 3)) == pytest.approx((2 + 3 + 1 + 2) / 3 / 4)
    # inactive agents are invisible and not averaged over
    st2 = _state([(0, 0), (2, 2), (5, 5), (0, 3)], active=[True, False, True, True])
    assert float(M.local_agent_density(st2, 2)) == pytest.approx((0 + 0 + 0) / 3 / 3)
    assert float(M.local_agent_density(st2, 3)) == pytest.approx((1 + 0 + 1) / 3 / 3)


def test_local_agent_density_jits_and_vmaps():
    st = _state([(0, 0), (2, 2), (5, 5), (0, 3)])
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), st)
    out = jax.jit(jax.vmap(lambda s: M.local_agent_density(s, 2)))(batch)
    assert out.shape == (2,) and np.allclose(out, 4 / 12)
