"""PRIMAL2 behind the Policy protocol: wiring (observation -> network -> POGEMA logits), history and
stillness, next goals in lifelong mode, no retrace, STEAM / CS-PIBT composition, registry and CLI.
Tiny shapes (10x10 maps, <= 8 agents, <= 12 steps) with random (untrained) weights."""

from __future__ import annotations

from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import cost2go, env, runner
from steam_jax.policies.primal2.network import init_params, network_apply, zero_carry
from steam_jax.policies.primal2.policy import (
    PRIMAL2_TO_POGEMA,
    history_start,
    history_step,
    make_primal2_policy,
    to_pogema_logits,
    to_primal2_actions,
)
from steam_jax.types import MOVES_NP, Task
from conftest import SHARED  # the one place ../shared is resolved

HISTORY_LEN = 30
REF_OBS = SHARED / "primal2-reference" / "observations"
#: PRIMAL2's action2dir (github.com/marmotlab/PRIMAL2): stay, right, down, left, up as (d_row, d_col)
PRIMAL2_DIRS = np.array([[0, 0], [0, 1], [1, 0], [0, -1], [-1, 0]])


@pytest.fixture(scope="module")
def params():
    return init_params(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def policy(params):
    return make_primal2_policy(params)


@pytest.fixture(scope="module")
def fns(policy):
    """One jitted init/apply for the whole module (every scene below has N = 6 agents on 10x10)."""
    traces = [0]

    def apply(p, s, o, k):
        traces[0] += 1  # runs at trace time only
        return policy.apply(p, s, o, k)

    return {"init": jax.jit(policy.init), "apply": jax.jit(apply), "traces": traces}


def random_task(seed, n=6, size=10, density=0.2, num_goals=1):
    from steam_jax import tasks

    rng = np.random.default_rng(seed)
    obst = rng.random((size, size)) < density
    return tasks.sample_task(jax.random.PRNGKey(seed), obst, n, num_goals=num_goals)


# ----------------------------------------------------------------------------- actions


def test_action_remap_matches_the_move_tables():
    for i, d in enumerate(PRIMAL2_DIRS):  # PRIMAL2 action i moves like POGEMA action PRIMAL2_TO_POGEMA[i]
        np.testing.assert_array_equal(MOVES_NP[PRIMAL2_TO_POGEMA[i]], d)
    logits = jnp.eye(5)  # row i: PRIMAL2 action i preferred
    pog = np.asarray(to_pogema_logits(logits))
    assert np.argmax(pog, axis=1).tolist() == list(PRIMAL2_TO_POGEMA)
    np.testing.assert_array_equal(np.asarray(to_primal2_actions(jnp.asarray(PRIMAL2_TO_POGEMA))), np.arange(5))


# ----------------------------------------------------------------------------- history


class _Hist:
    """The policy's history bookkeeping, fed one observation at a time."""

    _step = staticmethod(jax.jit(history_step))

    def __init__(self, start):
        self.h, self.prev = history_start(jnp.asarray(start)), jnp.asarray(start)

    def push(self, p):
        self.h, last, still = self._step(self.h, self.prev, jnp.asarray(p))
        self.prev = jnp.asarray(p)
        return last, still


def test_history_boundary_hand_scene():
    """One agent: stays 3 steps at A, moves to B, then stays. The history holds 30 entries ending at
    the current cell, so A is visible for 29 observations after the move, then the agent is still."""
    a, b = np.array([[2, 2]]), np.array([[2, 3]])
    hist = _Hist(a)
    out = []
    for p in [a] * 3 + [b] * 40:
        last, still = hist.push(p)
        out.append((tuple(np.asarray(last)[0]), bool(still[0])))
    assert out[0] == ((2, 2), True) and out[2] == ((2, 2), True)  # never moved: still, last = current
    first_b = 3
    assert out[first_b] == ((2, 2), False)
    assert out[first_b + HISTORY_LEN - 2] == ((2, 2), False)  # A is the oldest of the 30 entries
    assert out[first_b + HISTORY_LEN - 1] == ((2, 3), True)  # A fell out of the history
    # back and forth: the last distinct cell is the most recent one
    hist = _Hist(a)
    for p in (a, b, a, a):
        last, still = hist.push(p)
    assert tuple(np.asarray(last)[0]) == (2, 3) and not bool(still[0])


@pytest.mark.skipif(not REF_OBS.is_dir(), reason="PRIMAL2 reference observations not found")
def test_history_state_matches_the_official_scenes():
    """The reference scenes give each agent's official history and the (last_positions, still) the
    observer uses; feeding the history to the policy's bookkeeping entry by entry gives exactly those."""
    checked = 0
    for f in sorted(REF_OBS.glob("scene_*.npz")):
        z = np.load(f)
        hist, lens = z["histories"], z["history_len"]
        for k in range(len(lens)):
            h = _Hist(hist[k:k + 1, 0])
            for t in range(int(lens[k])):
                last, still = h.push(hist[k:k + 1, t])
            np.testing.assert_array_equal(np.asarray(last)[0], z["last_positions"][k])
            assert bool(still[0]) == bool(z["still"][k])
            checked += 1
    assert checked > 500


# ----------------------------------------------------------------------------- wiring


def _manual_obs(obs, last, still, next_fields=None):
    from steam_jax.policies.primal2.observe import observe

    ng = obs.goals if obs.next_goals is None else obs.next_goals
    nf = obs.fields if next_fields is None else next_fields
    return observe(obs.obstacles, obs.positions, obs.goals, ng, last, still, obs.fields, nf)


N = 6  # every scene: N agents on a 10x10 map, so one compiled init/apply serves all tests
_bfs = jax.jit(cost2go.distance_fields)


def _obs(st, fields, first=False):
    return runner.observation(st, fields, jnp.full((N,), -1 if first else 0, jnp.int32))


def test_policy_is_observe_then_network_then_remap(policy, params, fns):
    """Three steps by hand (public observe + network_apply with a carried LSTM state) equal the
    policy; the jitted apply is traced once for all of them (no retrace across steps)."""
    task = random_task(1, n=N)
    cfg = env.EnvConfig(max_episode_steps=8)
    st = env.reset(cfg, task)
    fields = _bfs(st.obstacles, st.goals)
    key = jax.random.PRNGKey(0)
    state = fns["init"](policy.params, _obs(st, fields, True), key)
    hist, carry = _Hist(st.positions), zero_carry(N)
    traces = None
    for t in range(3):
        obs = _obs(st, fields)
        logits, state = fns["apply"](policy.params, state, obs, jax.random.PRNGKey(t))
        traces = fns["traces"][0] if traces is None else traces
        assert logits.shape == (N, 5) and logits.dtype == jnp.float32 and np.isfinite(np.asarray(logits)).all()
        maps, vec = _manual_obs(obs, *hist.push(obs.positions))
        assert maps.shape == (N, 11, 11, 11) and vec.shape == (N, 3)
        ref, _, carry = network_apply(params, maps, vec, carry)
        np.testing.assert_allclose(np.asarray(logits), np.asarray(to_pogema_logits(ref)), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(state.carry[1]), np.asarray(carry[1]), rtol=1e-5, atol=1e-5)
        st, _ = env.step(cfg, st, jnp.argmax(logits, -1).astype(jnp.int32))
    assert fns["traces"][0] == traces  # no retrace after the first step
    assert policy.default_action_mode == "argmax"


def test_next_goals_in_restart_mode(policy, fns):
    """Lifelong: obs.next_goals is goal_queue[goal_index + 1] (the current goal at the end of the
    queue), the policy's next-goal field is the unit BFS to it, recomputed after an arrival; in
    one-shot modes next_goals == goals and the next-goal field is obs.fields itself."""
    task = random_task(3, n=N, num_goals=3)
    cfg = env.EnvConfig(on_target="restart", max_episode_steps=20)
    st = env.reset(cfg, task)
    queue = np.asarray(task.goals)
    np.testing.assert_array_equal(np.asarray(runner.next_goals(st)), queue[:, 1])
    st_end = st.replace(goal_index=jnp.full((N,), 2, jnp.int32), goals=task.goals[:, 2])
    np.testing.assert_array_equal(np.asarray(runner.next_goals(st_end)), queue[:, 2])  # end of the queue
    # walk agent 0 to its goal along its field; the others wait
    fields = _bfs(st.obstacles, st.goals)
    key = jax.random.PRNGKey(0)
    ps = fns["init"](policy.params, _obs(st, fields, True), key)
    step = jax.jit(partial(env.step, cfg))
    greedy = jax.jit(cost2go.greedy_actions)
    arrived = False
    for _ in range(20):
        obs = _obs(st, fields)
        _, ps = fns["apply"](policy.params, ps, obs, key)
        np.testing.assert_array_equal(np.asarray(ps.next_fields), np.asarray(_bfs(st.obstacles, obs.next_goals)))
        np.testing.assert_array_equal(np.asarray(ps.next_goals), np.asarray(obs.next_goals))
        if arrived:
            break
        a = np.zeros(N, np.int32)
        a[0] = int(greedy(fields, st.obstacles, st.positions)[0])
        old = int(st.goal_index[0])
        st, _ = step(st, jnp.asarray(a))
        fields = _bfs(st.obstacles, st.goals)
        arrived = int(st.goal_index[0]) > old
    assert arrived  # agent 0 reached its first goal: its next goal is now queue[0, 2]
    np.testing.assert_array_equal(np.asarray(ps.next_goals)[0], queue[0, 2])
    # one-shot: next goals are the goals, nothing is computed
    st1 = env.reset(env.EnvConfig(), random_task(3, n=N))
    o1 = _obs(st1, _bfs(st1.obstacles, st1.goals), True)
    np.testing.assert_array_equal(np.asarray(o1.next_goals), np.asarray(o1.goals))
    _, p1 = fns["apply"](policy.params, fns["init"](policy.params, o1, key), o1, key)
    assert not np.asarray(p1.next_fields).any()  # never filled: obs.fields serves as the next field


def test_next_goal_bfs_runs_only_when_a_next_goal_changes():
    """Batched, the next-goal BFS stays inside its guard in the compiled program (it reads only the
    observation, so XLA would otherwise hoist it and run it on every step)."""
    from types import SimpleNamespace

    from hlo_loops import hoisted_loops  # tests/ helper
    from steam_jax.policies.primal2.policy import _next_goal_fields

    def nf(obstacles, next_goals, has_next, old_goals, old_fields):
        return _next_goal_fields(SimpleNamespace(obstacles=obstacles), next_goals, has_next,
                                 SimpleNamespace(next_goals=old_goals, next_fields=old_fields))

    t = random_task(3, n=N)
    b = 2
    obst = jnp.stack([t.obstacles] * b)
    goals = jnp.stack([t.goals[:, 0], t.goals[:, 0]])
    old = goals.at[1].set(jnp.roll(goals[1], 1, axis=0))  # episode 1's next goals changed
    fields0 = jnp.zeros((b, N) + t.obstacles.shape, jnp.float32)
    fn = jax.jit(jax.vmap(nf))
    args = (obst, goals, jnp.ones((b, N), bool), old, fields0)
    out = np.asarray(fn(*args))
    assert not out[0].any()  # nothing changed: no BFS, the old fields
    np.testing.assert_array_equal(out[1], np.asarray(_bfs(t.obstacles, goals[1])))
    assert hoisted_loops(fn.lower(*args).compile().as_text(), "primal2_next_fields") == []


# ----------------------------------------------------------------------------- STEAM, shield


def _dense_task(seed):
    rng = np.random.default_rng(seed)
    while True:
        obst = rng.random((10, 10)) < 0.25
        free = np.argwhere(~obst)
        cells = free[rng.choice(len(free), 2 * N, replace=False)]
        starts, goals = cells[:N], cells[N:]
        f = np.asarray(_bfs(jnp.asarray(obst), jnp.asarray(goals, jnp.int32)))
        if np.all(np.isfinite(f[np.arange(N), starts[:, 0], starts[:, 1]])):
            return Task(jnp.asarray(obst), jnp.asarray(starts, jnp.int32), jnp.asarray(goals[:, None], jnp.int32),
                        jnp.array([10, 10], jnp.int32))


def test_steam_wraps_primal2_and_its_fields_reach_channel_4(policy, fns):
    from steam_jax import steam
    from steam_jax.policies.primal2.policy import observe_step

    steam_dir = Path(steam.__file__).parent
    for f in steam_dir.glob("*.py"):  # STEAM stays policy-agnostic
        assert "primal2" not in f.read_text().lower(), f
    wrapped = steam.wrap(policy, steam.SteamConfig(temporal=False, emergent=False))
    assert wrapped.default_action_mode == "argmax"
    key = jax.random.PRNGKey(0)
    w_init, w_apply = jax.jit(wrapped.init), jax.jit(wrapped.apply)
    for seed in range(20):  # find a scene where STEAM's spatial module re-routes someone
        st = env.reset(env.EnvConfig(), _dense_task(seed))
        fields = _bfs(st.obstacles, st.goals)
        obs = _obs(st, fields, True)
        logits, ws = w_apply(wrapped.params, w_init(wrapped.params, obs, key), obs, key)
        if not np.array_equal(np.asarray(ws.fields), np.asarray(fields)):
            break
    else:
        pytest.fail("no scene with a STEAM re-route")
    corrected = obs.replace(fields=ws.fields)
    inner = fns["init"](policy.params, obs, key)
    ref, _ = fns["apply"](policy.params, inner, corrected, key)  # PRIMAL2 on STEAM's fields
    np.testing.assert_allclose(np.asarray(logits), np.asarray(ref), rtol=1e-6, atol=1e-6)
    see = jax.jit(lambda o, s: observe_step(o, s)[0])
    m0, m1 = np.asarray(see(obs, inner)), np.asarray(see(corrected, inner))
    np.testing.assert_array_equal(m0[:, :4], m1[:, :4])  # positions, goals, obstacles: unchanged
    assert (m0[:, 4] != m1[:, 4]).any()  # the cost-to-go channel sees STEAM's penalties


# ----------------------------------------------------------------------------- registry, CLI, errors


def test_registry_checkpoint_and_bad_inputs(params, tmp_path, monkeypatch):
    from steam_jax.policies import registry
    from steam_jax.policies.primal2 import policy as pmod
    from steam_jax.policies.primal2.checkpoint import save_checkpoint

    path = save_checkpoint(tmp_path / "p.msgpack", params, {"note": "random"})
    pol = registry.make_policy("primal2", checkpoint=str(path))
    assert pol.name == "primal2" and pol.default_action_mode == "argmax"
    with pytest.raises(ValueError, match="does not exist"):
        registry.make_policy("primal2", checkpoint=str(tmp_path / "missing.msgpack"))
    monkeypatch.delenv(pmod.CHECKPOINT_ENV, raising=False)
    monkeypatch.setattr(pmod, "_REPO_CHECKPOINTS", tmp_path / "nowhere")
    with pytest.raises(ValueError, match="no PRIMAL2 checkpoint.*--checkpoint"):
        registry.make_policy("primal2")
    monkeypatch.setenv(pmod.CHECKPOINT_ENV, str(path))
    assert pmod.default_checkpoint() == str(path)
    bad = {k: v for k, v in params.items() if k != "lstm"}
    with pytest.raises(ValueError, match="lstm"):
        make_primal2_policy(bad)
    with pytest.raises(ValueError, match="dtype"):
        make_primal2_policy(params, dtype="float16")


def test_cli_eval_with_steam_and_shield(params, tmp_path):
    """`steam-jax eval --policy primal2 --steam --shield cs-pibt`: STEAM and the CS-PIBT shield
    compose with PRIMAL2 in one jitted rollout; the shield sends only conflict-free moves."""
    import json

    from steam_jax import cli
    from steam_jax.policies.primal2.checkpoint import save_checkpoint

    ck = save_checkpoint(tmp_path / "p.msgpack", params)
    out = tmp_path / "r.json"
    rc = cli.main(["eval", "--generator", "maze", "--size", "10", "--num-maps", "2", "--agents", str(N),
                   "--max-steps", "6", "--policy", "primal2", "--checkpoint", str(ck), "--steam",
                   "--shield", "cs-pibt", "--quiet", "--out", str(out)])
    assert rc == 0
    recs = json.loads(out.read_text())
    assert {r["algorithm"] for r in recs} == {"primal2-STEAM+cs-pibt"} and len(recs) == 2
    for r in recs:
        assert r["metrics"]["blocked"] == 0 and r["metrics"]["invalid_actions"] == 0
