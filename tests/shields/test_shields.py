"""Tests of the CS-PIBT shield and the stall escape (steam_jax.shields).

Invariants checked on random dense scenes (vmapped batches, fixed shapes so each config compiles once):
no vertex conflict, no edge swap, only legal cells, rotations only when allowed, and the env never
blocks a shielded move under any of POGEMA's three collision systems (checked against a numpy
restatement of POGEMA's rules, against pogema itself, and against steam_jax.env once it exists).
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import cost2go
from steam_jax.policies.base import select_actions
from steam_jax.policies.greedy import greedy_logits, make_greedy_policy
from steam_jax.shields import (
    ActionFilter,
    agent_priorities,
    apply_filters,
    check_probabilities,
    cs_pibt_step,
    filtered_policy,
    init_filters,
    make_cs_pibt,
    make_filters,
    make_stall_escape,
)
from steam_jax.types import MOVES_NP, Observation

SYSTEMS = ("soft", "priority", "block_both")
_greedy = jax.jit(greedy_logits)
_fields = jax.jit(cost2go.distance_fields)


# ----------------------------------------------------------------------------------------------------
# numpy reference: POGEMA 1.4.0's move rules (restated from the team's verified reference) and checks


def pogema_step(system, pos, act, active, obst):
    """Final positions (N, 2) under POGEMA's rules; agents not active stay and occupy nothing."""
    h, w = obst.shape
    t = pos + MOVES_NP[act]
    inside = (t[:, 0] >= 0) & (t[:, 0] < h) & (t[:, 1] >= 0) & (t[:, 1] < w)
    free = np.zeros(len(pos), bool)
    free[inside] = ~obst[t[inside, 0], t[inside, 1]]
    n = len(pos)
    new = pos.copy()
    if system == "priority":
        occ = {tuple(p) for p, a in zip(pos, active) if a}
        for i in range(n):
            if active[i] and free[i] and tuple(t[i]) not in occ:
                occ.discard(tuple(pos[i]))
                occ.add(tuple(t[i]))
                new[i] = t[i]
        return new
    if system == "block_both":
        cur = {tuple(pos[j]) for j in range(n) if active[j]}
        tgts = [tuple(t[j]) for j in range(n) if active[j]]
        for j in range(n):
            if active[j] and free[j] and tuple(t[j]) not in cur and tgts.count(tuple(t[j])) == 1:
                new[j] = t[j]
        return new
    mover = active & (act != 0) & free
    m0 = mover.copy()
    for i in range(n):
        for j in range(n):
            if i != j and m0[i] and m0[j] and (pos[j] == t[i]).all() and (t[j] == pos[i]).all():
                mover[i] = False
    changed = True
    while changed:
        changed = False
        final = np.where(mover[:, None], t, pos)
        stay = {tuple(final[j]) for j in range(n) if active[j] and not mover[j]}
        winner = {}
        for i in range(n):
            if mover[i]:
                c = tuple(t[i])
                if c in stay or c in winner:
                    mover[i] = False
                    changed = True
                else:
                    winner[c] = i
    return np.where(mover[:, None], t, pos)


def assert_shield_invariants(system, pos, act, active, obst, allow_rotations=False):
    """No conflict, legal cells, the collision system's following rule, rotations only if allowed."""
    h, w = obst.shape
    act = np.where(active, act, 0)
    t = pos + MOVES_NP[act]
    a = np.flatnonzero(active)
    assert ((act >= 0) & (act <= 4)).all()
    assert ((t[a] >= 0) & (t[a] < [h, w])).all(), "move off the map"
    assert not obst[t[a, 0], t[a, 1]].any(), "move into an obstacle"
    assert len({tuple(x) for x in t[a]}) == len(a), "vertex conflict"
    occupant = {tuple(pos[i]): i for i in a}
    for i in a:
        j = occupant.get(tuple(t[i]))
        if j is None or j == i:
            continue
        assert not (t[j] == pos[i]).all(), f"edge swap {i}<->{j}"
        if system == "priority":
            assert j < i, f"agent {i} follows higher index {j} under priority"
        if system == "block_both":
            raise AssertionError(f"agent {i} enters occupied cell of {j} under block_both")
    if not allow_rotations:
        # follow the "enters the cell of" pointers: every chain must end outside the occupied set
        for i in a:
            seen, k = set(), i
            while True:
                j = occupant.get(tuple(t[k]))
                if j is None or j == k:
                    break
                assert j not in seen and j != i, f"rotation through agent {i}"
                seen.add(j)
                k = j
    # the env executes every move
    new = pogema_step(system, pos, act, active, obst)
    np.testing.assert_array_equal(new[a], t[a], err_msg=f"{system}: a shielded move was blocked")


# ----------------------------------------------------------------------------------------------------
# random dense scenes

H = W = 7
N = 30
B = 48


def random_scenes(seed, batch=B, n=N, h=H, w=W):
    """Dense scenes: 0-20% obstacles, 40-100% of the free cells' worth of agents active."""
    rng = np.random.default_rng(seed)
    obst = np.zeros((batch, h, w), bool)
    pos = np.zeros((batch, n, 2), np.int32)
    goals = np.zeros((batch, n, 2), np.int32)
    active = np.zeros((batch, n), bool)
    for b in range(batch):
        while True:
            o = rng.random((h, w)) < rng.uniform(0.0, 0.2)
            free = np.argwhere(~o)
            if len(free) >= n:
                break
        obst[b] = o
        pos[b] = free[rng.permutation(len(free))[:n]]
        goals[b] = free[rng.integers(0, len(free), n)]
        active[b] = rng.random(n) < rng.uniform(0.4, 1.0)
    # peaked and flat distributions, with exact zeros
    conc = rng.choice([0.1, 1.0], size=(batch, n, 1))
    probs = rng.dirichlet(np.ones(5), size=(batch, n)) ** (1.0 / conc)
    probs = np.where(rng.random(probs.shape) < 0.2, 0.0, probs)
    probs[..., 0] += 1e-3
    probs /= probs.sum(-1, keepdims=True)
    prio = rng.random((batch, n)).astype(np.float32)
    first = rng.integers(0, 5, (batch, n)).astype(np.int32)
    return dict(obst=obst, pos=pos, goals=goals, active=active, probs=probs.astype(np.float32), prio=prio,
                first=first)


def corridor_scenes(seed, batch=16, n=8, length=W * H):
    """1-wide corridors (with a few side pockets), agents on random cells, preferences head-on."""
    rng = np.random.default_rng(seed)
    h, w = H, W
    obst = np.ones((batch, h, w), bool)
    pos = np.zeros((batch, N, 2), np.int32)
    goals = np.zeros((batch, N, 2), np.int32)
    active = np.zeros((batch, N), bool)
    probs = np.zeros((batch, N, 5), np.float32)
    for b in range(batch):
        r = rng.integers(1, h - 1)
        obst[b, r, :] = False
        for c in rng.choice(w, 2, replace=False):
            obst[b, r + rng.choice([-1, 1]), c] = False
        free = np.argwhere(~obst[b])
        k = min(n, len(free) - 1)
        pos[b, :k] = free[rng.permutation(len(free))[:k]]
        pos[b, k:] = free[0]  # inactive padding
        active[b, :k] = True
        right = rng.random(k) < 0.5
        probs[b, :k, 4] = np.where(right, 0.8, 0.05)
        probs[b, :k, 3] = np.where(right, 0.05, 0.8)
        probs[b, :k, 0] = 0.1
        probs[b, :k, 1:3] = 0.025
        probs[b, k:, 0] = 1.0
        goals[b] = pos[b]
    prio = rng.random((batch, N)).astype(np.float32)
    return dict(obst=obst, pos=pos, goals=goals, active=active, probs=probs, prio=prio,
                first=np.argmax(probs, -1).astype(np.int32))


_SHIELDS = {}


def batched_shield(system, ordering, allow_rotations):
    key = (system, ordering, allow_rotations)
    if key not in _SHIELDS:
        def one(pos, goals, probs, prio, obst, k, active, first):
            return cs_pibt_step(pos, goals, probs, prio, obst, k, active=active, first_actions=first,
                           collision_system=system, ordering=ordering, allow_rotations=allow_rotations)
        _SHIELDS[key] = jax.jit(jax.vmap(one))
    return _SHIELDS[key]


def run_batch(scene, system, ordering="probs", allow_rotations=False, seed=0, keys=None):
    fn = batched_shield(system, ordering, allow_rotations)
    if keys is None:
        keys = jax.random.split(jax.random.PRNGKey(seed), scene["pos"].shape[0])
    act, info = fn(scene["pos"], scene["goals"], scene["probs"], scene["prio"], scene["obst"], keys,
                   scene["active"], scene["first"])
    return np.asarray(act), jax.tree.map(np.asarray, info)


def run_scene(system="soft", ordering="probs", allow_rotations=False, *, pos, probs, prio, obst, goals=None,
              active=None, first=None, seed=0):
    """One small scene through the shared batched function: padded to (H, W) with obstacles (bottom/right,
    which changes nothing) and to N agents with inactive ones, tiled to the batch size."""
    pos = np.asarray(pos, np.int32)
    n, (h, w) = len(pos), np.shape(obst)
    o = np.ones((H, W), bool)
    o[:h, :w] = obst

    def pad(x, fill):
        x = np.asarray(x)
        return np.concatenate([x, np.full((N - n,) + x.shape[1:], fill, x.dtype)])

    scene = dict(
        obst=o, pos=pad(pos, 0), goals=pad(pos if goals is None else np.asarray(goals, np.int32), 0),
        probs=pad(np.asarray(probs, np.float32), 0.2), prio=pad(np.asarray(prio, np.float32), -1.0),
        active=pad(np.ones(n, bool) if active is None else active, False),
        first=pad(np.argmax(np.nan_to_num(np.asarray(probs, np.float32), nan=0.0), -1) if first is None else first,
                  0).astype(np.int32))
    scene = {k: np.broadcast_to(v, (B,) + v.shape) for k, v in scene.items()}
    act, info = run_batch(scene, system, ordering, allow_rotations, seed)
    return act[0, :n], jax.tree.map(lambda x: x[0], info)


@pytest.fixture(scope="module")
def dense():
    return random_scenes(0)


@pytest.fixture(scope="module")
def corridors():
    return corridor_scenes(1)


@pytest.mark.parametrize("system", SYSTEMS)
def test_no_conflict_dense_and_corridors(system, dense, corridors):
    for scene in (dense, corridors):
        act, info = run_batch(scene, system)
        assert info.complete.all()
        assert (info.iterations <= 2 * N).all()
        for b in range(act.shape[0]):
            assert_shield_invariants(system, scene["pos"][b], act[b], scene["active"][b], scene["obst"][b])
        assert (act[~scene["active"]] == 0).all()


@pytest.mark.parametrize("ordering", ["action", "sample", "gumbel"])
def test_orderings_conflict_free(ordering, dense):
    act, info = run_batch(dense, "soft", ordering=ordering, seed=3)
    for b in range(act.shape[0]):
        assert_shield_invariants("soft", dense["pos"][b], act[b], dense["active"][b], dense["obst"][b])


def test_shield_moves_agents(dense):
    """Not vacuous: most active agents whose first choice is legal get it; many agents move."""
    act, _ = run_batch(dense, "soft", ordering="action")
    a = dense["active"]
    assert (act[a] != 0).mean() > 0.3
    # the highest-priority active agent of each scene gets its first choice when that cell is free
    for b in range(act.shape[0]):
        idx = np.flatnonzero(a[b])
        top = idx[np.argmax(dense["prio"][b, idx])]
        t = dense["pos"][b, top] + MOVES_NP[dense["first"][b, top]]
        inside = (0 <= t[0] < H) and (0 <= t[1] < W) and not dense["obst"][b, t[0], t[1]]
        occupied = any((dense["pos"][b, j] == t).all() for j in idx if j != top)
        if inside and not occupied:
            assert act[b, top] == dense["first"][b, top]


def test_rotations_only_when_allowed(dense):
    act, _ = run_batch(dense, "soft", allow_rotations=True)
    for b in range(act.shape[0]):
        assert_shield_invariants("soft", dense["pos"][b], act[b], dense["active"][b], dense["obst"][b],
                                 allow_rotations=True)
    with pytest.raises(ValueError, match="only legal under collision_system='soft'"):
        make_cs_pibt("priority", allow_rotations=True)


def test_two_by_two_rotation():
    """Four agents in a 2x2 room, all wanting to turn clockwise: PIBT rotates them only if allowed."""
    obst = np.ones((4, 4), bool)
    obst[1:3, 1:3] = False
    pos = np.array([[1, 1], [1, 2], [2, 2], [2, 1]], np.int32)  # clockwise: right, down, left, up
    want = np.array([4, 2, 3, 1])
    probs = np.full((4, 5), 0.01, np.float32)
    probs[np.arange(4), want] = 0.96
    sc = dict(pos=pos, probs=probs, prio=[4.0, 3, 2, 1], obst=obst)
    rot, _ = run_scene("soft", allow_rotations=True, **sc)
    np.testing.assert_array_equal(rot, want)
    assert_shield_invariants("soft", pos, rot, np.ones(4, bool), obst, allow_rotations=True)
    for system in SYSTEMS:
        act, _ = run_scene(system, **sc)
        np.testing.assert_array_equal(act, 0)  # the only moves out would close a cycle


# ----------------------------------------------------------------------------------------------------
# hand-built corridor: the priority agent passes, the other yields


def _corridor():
    # row 0 is a corridor, (1, 2) a side pocket
    obst = np.ones((2, 5), bool)
    obst[0, :] = False
    obst[1, 2] = False
    return obst


@pytest.mark.parametrize("system", SYSTEMS)
def test_corridor_priority_agent_passes(system):
    obst = _corridor()
    # A at (0,1) heads right, B at (0,2) heads left, above the pocket
    sc = dict(pos=[[0, 1], [0, 2]], goals=[[0, 4], [0, 0]], obst=obst,
              probs=[[0.1, 0.0, 0.0, 0.0, 0.9], [0.1, 0.0, 0.02, 0.88, 0.0]])
    a_first, _ = run_scene(system, prio=[2.0, 1.0], **sc)
    b_first, _ = run_scene(system, prio=[1.0, 2.0], **sc)
    if system == "block_both":
        # no occupied cell may be entered, so nobody can push: both wait whoever goes first
        np.testing.assert_array_equal(np.asarray(a_first), [0, 0])
        np.testing.assert_array_equal(np.asarray(b_first), [0, 0])
        return
    if system == "priority":
        # A (index 0) cannot follow B (index 1), so A cannot push B; B (higher index) may follow A
        np.testing.assert_array_equal(np.asarray(a_first), [0, 0])
        np.testing.assert_array_equal(np.asarray(b_first), [3, 3])
        return
    # soft: A pushes B into the pocket; with B first, B pushes A back
    np.testing.assert_array_equal(np.asarray(a_first), [4, 2])
    np.testing.assert_array_equal(np.asarray(b_first), [3, 3])


def test_corridor_rollout_both_pass():
    """Greedy + CS-PIBT filter on a corridor with a pocket: both agents reach their goals (the bare
    greedy policy deadlocks head-on forever)."""
    # a 2x7 corridor map padded with obstacles to the shared 9x9 / 20-agent shape (18 inactive agents)
    obst = np.ones((9, 9), bool)
    obst[0, :7] = False
    obst[1, 3] = False
    n = 20
    starts = np.zeros((n, 2), np.int32)
    goals = np.zeros((n, 2), np.int32)
    starts[:2] = [[0, 0], [0, 6]]
    goals[:2] = [[0, 6], [0, 0]]
    active = np.arange(n) < 2
    fields = _fields(jnp.asarray(obst), jnp.asarray(goals))
    filters, step = filters_and_step("soft")

    def run(filters_on):
        pos = starts.copy()
        fs = init_filters(filters, _obs(obst, pos, goals, fields, active=active))
        for t in range(20):
            obs = _obs(obst, pos, goals, fields, t, active=active)
            if filters_on:
                act, fs = step(fs, obs, jax.random.PRNGKey(t))
            else:
                act = select_actions(_greedy(obs), None)
            pos = pogema_step("soft", pos, np.asarray(act), active, obst)
            if (pos[:2] == goals[:2]).all():
                return t + 1
        return None

    assert run(False) is None
    steps = run(True)
    # Optimum: to pass, one agent must step into the pocket and back, 6 + 2 moves, so no plan is
    # shorter than 8 steps; the shield finds such a plan (8 exactly: both arrive at step 8).
    assert steps == 8, steps


def _obs(obst, pos, goals, fields, t=0, active=None, last=None):
    n = pos.shape[0]
    return Observation(
        obstacles=jnp.asarray(obst), positions=jnp.asarray(pos, jnp.int32), goals=jnp.asarray(goals, jnp.int32),
        fields=fields, active=jnp.ones((n,), bool) if active is None else jnp.asarray(active),
        last_actions=jnp.full((n,), -1, jnp.int32) if last is None else jnp.asarray(last),
        step=jnp.int32(t))


# ----------------------------------------------------------------------------------------------------
# filters: determinism, off = bare, rollouts never blocked, priorities, bad input


@pytest.fixture(scope="module")
def warehouse_like():
    """A 9x9 map with two shelf rows and 20 agents: dense enough to jam greedy."""
    obst = np.zeros((9, 9), bool)
    obst[2, 1:8] = True
    obst[6, 1:8] = True
    obst[4, 4] = True
    rng = np.random.default_rng(5)
    free = np.argwhere(~obst)
    pos = free[rng.permutation(len(free))[:20]].astype(np.int32)
    goals = free[rng.permutation(len(free))[:20]].astype(np.int32)
    fields = _fields(jnp.asarray(obst), jnp.asarray(goals))
    return obst, pos, goals, fields


_FILTER_STEPS = {}


def filters_and_step(system):
    """(stall escape k=2, CS-PIBT) for ``system`` and a jitted ``step(fstates, obs, key, logits=greedy)``
    (argmax selection, then the filters), shared by tests so each system compiles once."""
    if system not in _FILTER_STEPS:
        filters = make_filters("cs-pibt", stall_escape=2, collision_system=system)

        @jax.jit
        def filt(fs, obs, logits, key):
            return apply_filters(filters, None, fs, obs, logits, select_actions(logits, key, "argmax"), key)

        def step(fs, obs, key, logits=None):
            return filt(fs, obs, _greedy(obs) if logits is None else logits, key)

        _FILTER_STEPS[system] = (filters, step)
    return _FILTER_STEPS[system]




@pytest.mark.parametrize("system", SYSTEMS)
def test_filter_rollout_never_blocked(system, warehouse_like):
    """Greedy + stall escape + CS-PIBT for 25 steps: every step conflict-free and fully executed."""
    obst, pos, goals, fields = warehouse_like
    filters, step_fn = filters_and_step(system)
    assert [f.name.split("[")[0] for f in filters] == ["stall2", "cs-pibt"]
    fs = init_filters(filters, _obs(obst, pos, goals, fields))
    moved = 0
    for t in range(25):
        act, fs = step_fn(fs, _obs(obst, pos, goals, fields, t), jax.random.PRNGKey(t))
        act = np.asarray(act)
        assert_shield_invariants(system, pos, act, np.ones(len(pos), bool), obst)
        new = pogema_step(system, pos, act, np.ones(len(pos), bool), obst)
        moved += int((new != pos).any(-1).sum())
        pos = new
    assert moved > 25  # agents do move
    assert int(fs[1].num_fallbacks) == 0


def test_against_pogema(warehouse_like):
    """pogema 1.4.0 itself executes every shielded move (3 collision systems, 6 steps each)."""
    pogema = pytest.importorskip("pogema")
    obst, pos0, goals, fields = warehouse_like
    grid = "\n".join("".join("#" if x else "." for x in row) for row in obst)
    for system in SYSTEMS:
        filters, step_fn = filters_and_step(system)
        gc = pogema.GridConfig(map=grid, agents_xy=pos0.tolist(), targets_xy=goals.tolist(), collision_system=system,
                               on_target="nothing", obs_radius=2, max_episode_steps=64, observation_type="MAPF")
        env = pogema.pogema_v0(gc)
        env.reset()
        pos = np.array(env.grid.get_agents_xy(ignore_borders=True), np.int32)
        np.testing.assert_array_equal(pos, pos0)
        fs = init_filters(filters, _obs(obst, pos, goals, fields))
        for t in range(6):
            act, fs = step_fn(fs, _obs(obst, pos, goals, fields, t), jax.random.PRNGKey(t))
            act = np.asarray(act)
            env.step(act.tolist())
            new = np.array(env.grid.get_agents_xy(ignore_borders=True), np.int32)
            np.testing.assert_array_equal(new, pos + MOVES_NP[act], err_msg=f"{system} step {t}")
            pos = new


@pytest.mark.parametrize("system", SYSTEMS)
def test_against_steam_env(system, warehouse_like):
    """steam_jax.env never reports a shielded agent as blocked."""
    from steam_jax import env as E
    from steam_jax.types import Task

    obst, pos0, goals, fields = warehouse_like
    cfg = E.EnvConfig(collision_system=system, on_target="nothing", max_episode_steps=64)
    task = Task(obstacles=jnp.asarray(obst), starts=jnp.asarray(pos0), goals=jnp.asarray(goals)[:, None, :],
                map_shape=jnp.array(obst.shape, jnp.int32))
    state = E.reset(cfg, task)
    filters, step_fn = filters_and_step(system)
    fs = init_filters(filters, _obs(obst, pos0, goals, fields))
    env_step = jax.jit(lambda s, a: E.step(cfg, s, a))
    for t in range(12):
        obs = _obs(obst, np.asarray(state.positions), np.asarray(state.goals), fields, t, active=state.active)
        act, fs = step_fn(fs, obs, jax.random.PRNGKey(t))
        state, info = env_step(state, act)
        assert not np.asarray(info.blocked).any(), f"{system} step {t}: {np.flatnonzero(np.asarray(info.blocked))}"


def test_identical_keys_identical_actions(dense):
    a1, _ = run_batch(dense, "soft", ordering="gumbel", seed=7)
    a2, _ = run_batch(dense, "soft", ordering="gumbel", seed=7)
    a3, _ = run_batch(dense, "soft", ordering="gumbel", seed=8)
    np.testing.assert_array_equal(a1, a2)
    assert (a1 != a3).any()  # the key matters


def test_off_is_bare_policy(warehouse_like):
    obst, pos, goals, fields = warehouse_like
    obs = _obs(obst, pos, goals, fields)
    logits = greedy_logits(obs) + jax.random.normal(jax.random.PRNGKey(1), (len(pos), 5))
    for mode in ("argmax", "sample"):
        bare = select_actions(logits, jax.random.PRNGKey(2), mode)
        out, states = apply_filters((), (), (), obs, logits, bare, jax.random.PRNGKey(3))
        assert out is bare and states == ()
    # the filtered-policy wrapper with no filters reproduces the bare policy's actions
    pol = make_greedy_policy()
    wrapped = filtered_policy(pol, (), mode="argmax")
    st = wrapped.init(wrapped.params, obs, jax.random.PRNGKey(0))
    wl, _ = wrapped.apply(wrapped.params, st, obs, jax.random.PRNGKey(0))
    bl, _ = pol.apply(pol.params, (), obs, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(select_actions(wl, None)), np.asarray(select_actions(bl, None)))
    assert make_filters(None, None) == ()


def _shift_filter(d):
    """A toy filter: action + d (mod 5), counting its calls; to check composition order and state."""
    return ActionFilter(init=lambda p, obs, key: jnp.int32(0),
                        apply=lambda p, s, obs, logits, a, key: ((a + p["d"]) % 5, s + 1),
                        params={"d": jnp.int32(d)}, name=f"shift{d}")


def test_filters_compose_in_order_and_filtered_policy_matches(warehouse_like):
    obst, pos, goals, fields = warehouse_like
    obs = _obs(obst, pos, goals, fields)
    # filters run left to right with their own params and states
    filters = (_shift_filter(1), make_stall_escape(1), _shift_filter(2))
    acts = jnp.arange(len(pos), dtype=jnp.int32) % 5
    fs = init_filters(filters, obs)
    out, fs = apply_filters(filters, None, fs, obs, jnp.zeros((len(pos), 5)), acts, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(out), (np.asarray(acts) + 3) % 5)  # no stall at the first step
    assert int(fs[0]) == 1 and int(fs[2]) == 1
    out, _ = apply_filters(filters, ({"d": 0}, filters[1].params, {"d": 4}), fs, obs, jnp.zeros((len(pos), 5)), acts,
                           jax.random.PRNGKey(0))
    assert (np.asarray(out) != (np.asarray(acts) + 4) % 5).any()  # stall escape fired at the 2nd step (k=1)
    with pytest.raises(ValueError, match="must match"):
        apply_filters(filters, None, fs[:2], obs, jnp.zeros((len(pos), 5)), acts, jax.random.PRNGKey(0))
    # the filtered-policy wrapper = select, then filter, as one Policy
    pol = make_greedy_policy()
    wrapped = filtered_policy(pol, filters, mode="sample")
    st = wrapped.init(wrapped.params, obs, jax.random.PRNGKey(0))
    wl, (pst, fst) = wrapped.apply(wrapped.params, st, obs, jax.random.PRNGKey(4))
    k_pol, k_sel, k_filt = jax.random.split(jax.random.PRNGKey(4), 3)
    logits, _ = pol.apply(pol.params, (), obs, k_pol)
    ref, _ = apply_filters(filters, None, init_filters(filters, obs), obs, logits,
                           select_actions(logits, k_sel, "sample"), k_filt)
    np.testing.assert_array_equal(np.asarray(select_actions(wl, None)), np.asarray(ref))
    np.testing.assert_array_equal(np.asarray(select_actions(wl, jax.random.PRNGKey(9), "sample")), np.asarray(ref))
    assert int(fst[0]) == 1
    assert wrapped.name == "greedy+shift1+stall1+shift2"


def test_vmap_over_episodes(dense):
    """The filter vmaps over episodes and equals the pure shield run per episode with its priorities."""
    filt = make_cs_pibt("soft")
    rng = np.random.default_rng(2)
    fields = rng.integers(0, 4, (B, N, H, W)).astype(np.float32)  # coarse values: ties in distance happen
    obs = Observation(jnp.asarray(dense["obst"]), jnp.asarray(dense["pos"]), jnp.asarray(dense["goals"]),
                      jnp.asarray(fields), jnp.asarray(dense["active"]), jnp.full((B, N), -1, jnp.int32),
                      jnp.zeros((B,), jnp.int32))
    logits = jnp.log(jnp.asarray(dense["probs"]))
    acts = jnp.asarray(dense["first"])
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    fs = jax.vmap(lambda o: filt.init(filt.params, o, None))(obs)
    out, fs = jax.jit(jax.vmap(filt.apply, in_axes=(None, 0, 0, 0, 0, 0)))(filt.params, fs, obs, logits, acts, keys)
    # reference: the pure shield with the priorities the filter should have used (eta = 1 off goal)
    pos = dense["pos"]
    eta = (pos != dense["goals"]).any(-1).astype(np.int32)
    np.testing.assert_array_equal(np.asarray(fs.eta), eta)
    dist = fields[np.arange(B)[:, None], np.arange(N)[None], pos[..., 0], pos[..., 1]]
    prio = np.asarray(jax.vmap(agent_priorities)(jnp.asarray(eta), jnp.asarray(dist)))
    scene = dict(dense, probs=np.asarray(jax.nn.softmax(logits, axis=-1)), prio=prio, first=dense["first"])
    ref, _ = run_batch(scene, "soft", ordering="action", keys=keys)
    np.testing.assert_array_equal(np.asarray(out), ref)
    changed = (np.asarray(out) != dense["first"]) & dense["active"]
    assert int(fs.num_overrides.sum()) == int(changed.sum()) > 0


def test_agent_priorities_rules():
    # eta first ('pibt'): 2 (eta 5) > 0 (eta 3, dist 9) > 1 (eta 3, dist 4) > 3 (eta 0)
    eta = jnp.array([3, 3, 5, 0])
    dist = jnp.array([9.0, 4.0, 1.0, jnp.inf])
    np.testing.assert_array_equal(np.asarray(agent_priorities(eta, dist, "pibt")), [2, 1, 3, 0])
    np.testing.assert_array_equal(np.asarray(agent_priorities(eta, dist, "distance")), [3, 2, 1, 0])
    # exact ties stay ties (dense ranks); the shield breaks them with its key, both ways over keys
    p = np.asarray(agent_priorities(jnp.array([1, 1, 0]), jnp.array([2.0, 2.0, 7.0])))
    np.testing.assert_array_equal(p, [1, 1, 0])
    obst = np.zeros((1, 3), bool)
    firsts = set()
    for s in range(12):  # two agents want the middle cell; the tie decides who gets it
        act, _ = run_scene(pos=[[0, 0], [0, 2]], probs=[[0, 0, 0, 0, 1.0], [0, 0, 0, 1.0, 0]], prio=[1.0, 1.0],
                           obst=obst, seed=s)
        firsts.add(int(np.argmax(act != 0)))
    assert firsts == {0, 1}


def test_eta_counts_steps_off_goal(warehouse_like):
    obst, pos, goals, fields = warehouse_like
    goals = goals.copy()
    goals[:5] = pos[:5]  # agents 0-4 sit on their goals
    _, step = filters_and_step("soft")
    obs = _obs(obst, pos, goals, fields)
    fs = init_filters(filters_and_step("soft")[0], obs)
    for t in range(3):  # the env is not stepped: nobody moves
        _, fs = step(fs, obs, jax.random.PRNGKey(t))
    np.testing.assert_array_equal(np.asarray(fs[1].eta), np.where(np.arange(len(pos)) < 5, 0, 3))
    np.testing.assert_array_equal(np.asarray(fs[0].stalled), np.where(np.arange(len(pos)) < 5, 0, 2))
    # a goal change (restart mode: the agent arrived) resets eta
    goals2 = goals.copy()
    goals2[7] = goals2[8]
    _, fs = step(fs, _obs(obst, pos, goals2, fields), jax.random.PRNGKey(3))
    np.testing.assert_array_equal(np.asarray(fs[1].eta)[5:10], [4, 4, 0, 4, 4])


def test_check_probabilities_rejects_bad_input():
    good = np.full((3, 5), 0.2)
    assert check_probabilities(good).dtype == np.float32
    bad_nan = good.copy()
    bad_nan[1, 2] = np.nan
    with pytest.raises(ValueError, match="agent 1 are not finite"):
        check_probabilities(bad_nan)
    bad_neg = good.copy()
    bad_neg[2] = [0.5, 0.6, -0.1, 0.0, 0.0]
    with pytest.raises(ValueError, match="agent 2 have a negative entry"):
        check_probabilities(bad_neg)
    bad_zero = good.copy()
    bad_zero[0] = 0.0
    with pytest.raises(ValueError, match="agent 0 are all zero"):
        check_probabilities(bad_zero)
    with pytest.raises(ValueError, match="sum to 2"):
        check_probabilities(good * 2)
    with pytest.raises(ValueError, match="shape"):
        check_probabilities(np.ones((3, 4)) / 4)


def test_bad_probabilities_fall_back_to_wait_in_jit():
    obst = np.zeros((3, 5), bool)
    pos = np.array([[0, 0], [2, 4], [1, 2]], np.int32)
    probs = np.array([[np.nan, 0, 0, 0, 1.0], [0.0, 0, 0, 0, 0], [0, 0, 0.5, 1.0, -0.5]], np.float32)
    act, info = run_scene(pos=pos, probs=probs, prio=[0.0, 1, 2], obst=obst)
    np.testing.assert_array_equal(act, 0)
    np.testing.assert_array_equal(info.fallback[:3], True)
    assert not info.fallback[3:].any()
    # a fallback agent can still be pushed out of the way by a valid higher-priority agent
    pos2 = np.array([[1, 1], [1, 2]], np.int32)
    probs2 = np.array([[0, 0, 0, 0, 1.0], [np.nan] * 5], np.float32)
    act2, _ = run_scene(pos=pos2, probs=probs2, prio=[2.0, 1.0], obst=obst)
    assert act2[0] == 4 and act2[1] in (1, 2, 4)
    assert_shield_invariants("soft", pos2, act2, np.ones(2, bool), obst)


def test_filter_counts_fallbacks(warehouse_like):
    """NaN logits (and all -inf logits) give NaN probabilities: the filter falls back and counts."""
    obst, pos, goals, fields = warehouse_like
    filters, step = filters_and_step("soft")
    obs = _obs(obst, pos, goals, fields)
    logits = _greedy(obs).at[0, 0].set(jnp.nan).at[2].set(-jnp.inf)
    fs = init_filters(filters, obs)
    for t in range(2):
        act, fs = step(fs, obs, jax.random.PRNGKey(t), logits)
        assert_shield_invariants("soft", pos, np.asarray(act), np.ones(len(pos), bool), obst)
    assert int(fs[1].num_fallbacks) == 4  # agents 0 and 2, twice


def test_bad_config_rejected():
    with pytest.raises(ValueError, match="unknown collision_system"):
        make_cs_pibt("hard")
    with pytest.raises(ValueError, match="unknown ordering"):
        make_cs_pibt(ordering="best")
    with pytest.raises(ValueError, match="unknown priority"):
        make_cs_pibt(priority="random")
    with pytest.raises(ValueError, match="k must be an integer >= 1"):
        make_stall_escape(0)
    with pytest.raises(ValueError, match="unknown shield"):
        make_filters("pibt2")
    assert isinstance(make_stall_escape(3), ActionFilter)


# ----------------------------------------------------------------------------------------------------
# stall escape


def test_stall_escape_after_k_steps():
    """Agent 0 keeps pushing into a wall (never moves); after k=3 stalled steps it gets a random valid
    move. Agent 1 waits on its goal and is never touched."""
    obst = np.zeros((3, 3), bool)
    obst[0, 1] = True
    pos = np.array([[1, 1], [2, 2]], np.int32)
    goals = np.array([[0, 0], [2, 2]], np.int32)
    fields = jnp.zeros((len(pos),) + obst.shape)  # unused by the stall escape
    filt = make_stall_escape(3)
    apply = jax.jit(filt.apply)
    obs = _obs(obst, pos, goals, fields)
    fs = filt.init(filt.params, obs, None)
    chosen = jnp.array([1, 0], jnp.int32)  # up, into the obstacle
    outs = []
    for t in range(5):
        out, fs = apply(filt.params, fs, obs, jnp.zeros((2, 5)), chosen, jax.random.PRNGKey(t))
        outs.append(np.asarray(out))
    # step 0 counts as moved; stalled = 0,1,2,3,4 -> escape at steps 3 and 4 only
    np.testing.assert_array_equal([o[0] for o in outs[:3]], [1, 1, 1])
    for o in outs[3:]:
        assert o[0] in (2, 3, 4)  # down, left or right: free and valid (up is the wall)
        assert o[1] == 0
    assert int(fs.num_escapes) == 2
    np.testing.assert_array_equal(np.asarray(fs.stalled), [4, 0])


def test_stall_escape_draws_uniformly_among_free_cells():
    obst = np.zeros((3, 3), bool)
    obst[0, 1] = True  # up is an obstacle
    pos = np.array([[1, 1], [1, 2]], np.int32)  # right is occupied by agent 1
    goals = np.array([[0, 0], [1, 2]], np.int32)
    fields = jnp.zeros((len(pos),) + obst.shape)  # unused by the stall escape
    filt = make_stall_escape(1)
    obs = _obs(obst, pos, goals, fields)

    def draw(key):
        fs = filt.init(filt.params, obs, None)
        fs = fs.replace(prev_positions=obs.positions, stalled=jnp.array([5, 0], jnp.int32))
        return filt.apply(filt.params, fs, obs, jnp.zeros((2, 5)), jnp.zeros(2, jnp.int32), key)[0][0]

    draws = np.asarray(jax.jit(jax.vmap(draw))(jax.random.split(jax.random.PRNGKey(0), 400)))
    assert set(np.unique(draws)) == {2, 3}  # down and left; never the wall (1) or the occupied cell (4)
    assert 0.4 < (draws == 2).mean() < 0.6


def test_stall_escape_k_is_traced_and_vmappable():
    obst = np.zeros((3, 3), bool)
    pos = np.array([[1, 1]], np.int32)
    goals = np.array([[0, 0]], np.int32)
    fields = jnp.zeros((len(pos),) + obst.shape)  # unused by the stall escape
    filt = make_stall_escape(2)
    obs = _obs(obst, pos, goals, fields)

    def first_escape(k):
        fs = filt.init(filt.params, obs, None)
        step = -1
        outs = []
        for t in range(6):
            out, fs = filt.apply({"k": k}, fs, obs, jnp.zeros((1, 5)), jnp.zeros(1, jnp.int32), jax.random.PRNGKey(t))
            outs.append(out[0])
        del step
        return jnp.argmax(jnp.stack(outs) != 0)

    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(first_escape))(jnp.array([1, 2, 4]))), [1, 2, 4])


# ----------------------------------------------------------------------------------------------------
# integration: the runner's filter hook, with STEAM


@pytest.mark.parametrize("system", ["priority"])
def test_runner_steam_stall_shield_never_blocked(system, warehouse_like):
    """greedy + STEAM + stall escape + CS-PIBT through runner.rollout: the env blocks no move (the
    unshielded greedy policy does get blocked on the same task)."""
    from steam_jax import runner, steam
    from steam_jax import env as E
    from steam_jax.types import Task

    obst, pos0, goals, _ = warehouse_like
    cfg = E.EnvConfig(collision_system=system, on_target="nothing", max_episode_steps=16)
    task = Task(obstacles=jnp.asarray(obst), starts=jnp.asarray(pos0), goals=jnp.asarray(goals)[:, None, :],
                map_shape=jnp.array(obst.shape, jnp.int32))
    # STEAM's emergent module only keeps the compile short; the composition is the same for any config
    pol = steam.wrap(make_greedy_policy(), steam.SteamConfig(spatial=False, temporal=False, emergent=True))
    filters = make_filters("cs-pibt", stall_escape=2, collision_system=system)
    def run(task, key, pol, filters):
        return jax.jit(lambda t, k: runner.rollout(cfg, pol, pol.params, t, k, filters=filters))(task, key)

    out = run(task, jax.random.PRNGKey(0), pol, filters)
    assert float(out.metrics["blocked"]) == 0.0
    assert float(out.metrics["moves"]) > 0
    assert float(out.metrics["invalid_actions"]) == 0.0
    bare = run(task, jax.random.PRNGKey(0), make_greedy_policy(), ())
    assert float(bare.metrics["blocked"]) > 0  # unshielded greedy does bump into others in this scene


def test_filter_protocol_has_its_own_module_and_no_import_circle():
    # cs_pibt and stall import the protocol from shields/base.py, never shields/wrappers (which imports them)
    import ast
    import inspect

    from steam_jax.shields import base, cs_pibt, stall, wrappers

    for mod in (cs_pibt, stall, base):
        names = set()
        for node in ast.walk(ast.parse(inspect.getsource(mod))):
            if isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module)
            elif isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
        assert "steam_jax.shields.wrappers" not in names and "steam_jax.shields" not in names, mod.__name__
    assert wrappers.ActionFilter is base.ActionFilter is ActionFilter
