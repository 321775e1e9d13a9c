"""STEAM with several modules at once, on hand-built scenes whose expectations are computed in the test.

The expected logits come from the paper's formulas written out here with plain Python (Dijkstra,
greedy logits, the temporal and the emergent term), fed with the interventions derived by hand in
the comments. So a wrong field passed to the emergent term, sigma taken before the temporal term,
a delay that outlives its offset, a cap that is not applied or a goal change that keeps a stale
correction each break one assertion.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from grid_reference import dijkstra_field

from steam_jax import cost2go
from steam_jax.policies.greedy import make_greedy_policy
from steam_jax.steam import SteamConfig, congestion_update, make_params, wrap
from steam_jax.steam import predict, spatial
from steam_jax.steam.vertex_cover import brute_force_cover_size, min_vertex_cover_jit
from steam_jax.types import Observation

EPS = 1e-3
BETA = 2.0
MOVES = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)]
update_jit = jax.jit(congestion_update, static_argnums=0)
FORM = SteamConfig().corrected_field  # the default form of the corrected field


def grid(rows):
    return np.array([[c == "#" for c in r] for r in rows])


def make_obs(obstacles, positions, goals, step=0, active=None):
    obstacles = jnp.asarray(obstacles)
    positions = jnp.asarray(positions, jnp.int32)
    goals = jnp.asarray(goals, jnp.int32)
    n = positions.shape[0]
    return Observation(
        obstacles=obstacles,
        positions=positions,
        goals=goals,
        fields=cost2go.distance_fields(obstacles, goals),
        active=jnp.ones((n,), bool) if active is None else jnp.asarray(active),
        last_actions=jnp.full((n,), -1, jnp.int32),
        step=jnp.int32(step),
    )


# ----------------------------------------------------------------- independent reference (plain Python)
def ref_field(obst, goal, pen=None, form=None):
    """Cost-to-go by Dijkstra: entering cell u costs 1 + pen[u]; 'exit' adds the cell's own pen."""
    form = FORM if form is None else form
    pen = np.zeros(obst.shape) if pen is None else pen
    dist = dijkstra_field(obst, goal, 1.0 + pen)  # entering u costs 1 + pen[u]
    if form == "exit":
        dist = dist + pen - pen[goal]
    return dist


def succ(obst, p):
    """POGEMA successor of every action (a blocked move stays)."""
    h, w = obst.shape
    out = []
    for dr, dc in MOVES:
        u = (p[0] + dr, p[1] + dc)
        out.append(u if 0 <= u[0] < h and 0 <= u[1] < w and not obst[u] else tuple(p))
    return out


def ref_greedy(obst, p, field):
    return np.array([BETA * (field[tuple(p)] - field[u]) for u in succ(obst, p)])


def ref_temporal(obst, p, v, h, gamma_time=4.0, gamma_dist=4.0):
    dv = ref_field(obst, tuple(v))
    lam = gamma_time / (h + EPS) + gamma_dist / (dv[tuple(p)] + EPS)
    return np.array([-lam * max(0.0, dv[tuple(p)] - dv[u]) for u in succ(obst, p)])


def ref_counts(obst, positions, active, fields, i, window=5):
    counts = np.zeros(5)
    for j in range(len(positions)):
        if j == i or not (active[i] and active[j]):
            continue
        if max(abs(positions[i][0] - positions[j][0]), abs(positions[i][1] - positions[j][1])) > window:
            continue
        own = fields[j][tuple(positions[j])]
        counts += [fields[j][u] < own for u in succ(obst, positions[i])]
    return counts


def ref_emergent(logits_time, counts, alpha=0.3):
    return -alpha * np.std(logits_time) * counts  # population std, as in the paper


def run_apply(pol, obs_list, key=jax.random.PRNGKey(0)):
    """Apply the wrapped policy to successive observations; returns logits and final state."""
    apply = jax.jit(pol.apply)
    st = jax.jit(pol.init)(pol.params, obs_list[0], key)
    out = []
    for obs in obs_list:
        logits, st = apply(pol.params, st, obs, key)
        out.append(np.asarray(logits))
    return out, st


# ----------------------------------------------------------------- scene: a crossing and a corridor
# Rows 0-4: agent 0 runs along row 2 (2,0) -> (2,4), agent 1 down column 2 (0,2) -> (4,2); both are
# predicted at (2,2) at h = 2. Agent 1 cannot avoid it (column corridor); agent 0 can, over row 0:
# 8 moves instead of 4, D = 4, phi = 16: a spatial point, agent 0 re-routed with pen 16 at (2,2).
# Row 6, a separate corridor: agent 2 (6,0) -> (6,4), agent 3 (6,4) -> (6,0), predicted at (6,2) at
# h = 2; nobody can avoid it: a residual point; the cover is {2} (lowest ids on ties), delayed at
# v = (6,2), h = 2.
SCENE = grid([".....", ".#.#.", ".....", "##.##", "##.##", "#####", "....."])
POS = [(2, 0), (0, 2), (6, 0), (6, 4)]
GOALS = [(2, 4), (4, 2), (6, 4), (6, 0)]
PEN0 = np.zeros(SCENE.shape)
PEN0[2, 2] = 16.0
# gamma_time = 2 in the composition scenes: with the default 4, agent 2's "right" logit 2 - lambda is
# exactly -2 and the std before and after the temporal term would coincide by symmetry.
GT = 2.0


def expected_logits(form, active=(True,) * 4, positions=POS, delay_h=2, emergent=True, delayed=True):
    fields = [ref_field(SCENE, GOALS[0], PEN0, form)] + [ref_field(SCENE, g) for g in GOALS[1:]]
    out = []
    for i in range(4):
        lt = ref_greedy(SCENE, positions[i], fields[i])
        if i == 2 and delayed and active[2] and delay_h >= 1:
            lt = lt + ref_temporal(SCENE, positions[2], (6, 2), delay_h, gamma_time=GT)
        if emergent:
            lt = lt + ref_emergent(lt, ref_counts(SCENE, positions, active, fields, i))
        out.append(lt)
    return np.array(out)


@pytest.mark.parametrize("form", ["enter", "exit"])
def test_all_modules_hand_scene(form):
    cfg = SteamConfig(corrected_field=form, max_points=8, gamma_time=GT)
    obs = make_obs(SCENE, POS, GOALS)
    u = update_jit(cfg, make_params(cfg), obs)
    pts = u["points"]
    assert int(pts.num_found) == 2 and int(pts.num_paired) == 2
    np.testing.assert_array_equal(np.asarray(pts.agents)[:2], [[0, 1], [2, 3]])
    np.testing.assert_array_equal(u["point_spatial"][:2], [True, False])
    np.testing.assert_array_equal(u["point_agent"][:2], [0, -1])
    np.testing.assert_array_equal(u["penalties"][0], PEN0)
    assert float(np.asarray(u["penalties"])[1:].sum()) == 0.0
    np.testing.assert_array_equal(u["cover"], [False, False, True, False])
    # the corrected field of agent 0, by hand: the detour over row 0 (8) beats 4 + 16
    f0 = np.asarray(u["fields"][0])
    assert f0[2, 0] == 8.0 and f0[1, 0] == 7.0 and f0[2, 1] == 9.0
    assert f0[2, 2] == (2.0 if form == "enter" else 18.0)  # 'exit': the cell pays its own penalty
    np.testing.assert_array_equal(f0, ref_field(SCENE, GOALS[0], PEN0, form))
    for j in (1, 2, 3):
        np.testing.assert_array_equal(np.asarray(u["fields"][j]), np.asarray(obs.fields[j]))

    pol = wrap(make_greedy_policy(beta=BETA), cfg)
    (logits,), st = run_apply(pol, [obs])
    expect = expected_logits(form)
    np.testing.assert_allclose(logits, expect, rtol=1e-5, atol=1e-5)
    # Hand numbers behind the reference, agent by agent:
    # agent 0 sees its corrected field: [wait, up, down, left, right] = [0, 2, 0, 0, -2]; its only
    # window neighbour with a downhill successor is agent 1 (C_1(2,1) = 3 - 4 < 0): counts [0,0,0,0,1].
    np.testing.assert_allclose(ref_greedy(SCENE, POS[0], ref_field(SCENE, GOALS[0], PEN0, form)), [0, 2, 0, 0, -2])
    np.testing.assert_allclose(logits[0], [0, 2, 0, 0, -2 - 0.3 * np.std([0, 2, 0, 0, -2])], rtol=1e-5)
    # agent 1 (static field) counts agent 0 with agent 0's CORRECTED field: J_0 = 8 at (2,0) and
    # every successor of (0,2) is below 8, so all five count; with the static J_0 (4) only down and
    # right would. A wrong field passed to the emergent term changes this row.
    fields_c = [ref_field(SCENE, GOALS[0], PEN0, form)] + [ref_field(SCENE, g) for g in GOALS[1:]]
    np.testing.assert_array_equal(ref_counts(SCENE, POS, [True] * 4, fields_c, 1), [1, 1, 1, 1, 1])
    fields_s = [ref_field(SCENE, g) for g in GOALS]
    np.testing.assert_array_equal(ref_counts(SCENE, POS, [True] * 4, fields_s, 1), [0, 0, 1, 0, 1])
    base1 = np.array([0.0, 0.0, 2.0, -2.0, -2.0])
    np.testing.assert_allclose(logits[1], base1 - 0.3 * np.std(base1), rtol=1e-5)
    # agent 2: greedy [0, 0, 0, 0, 2], temporal -lambda on "right" (lambda = 2/(2+eps) + 4/(2+eps)),
    # then the emergent term with sigma of the logits AFTER the temporal step; agent 3 (distance 4)
    # is its only neighbour with downhill successors (all five).
    lam = 2.0 / (2 + EPS) + 4.0 / (2 + EPS)
    lt2 = np.array([0.0, 0.0, 0.0, 0.0, 2.0 - lam])
    np.testing.assert_allclose(logits[2], lt2 - 0.3 * np.std(lt2), rtol=1e-5)
    wrong_sigma = lt2 - 0.3 * np.std([0.0, 0.0, 0.0, 0.0, 2.0])
    assert np.max(np.abs(logits[2] - wrong_sigma)) > 0.1
    assert int(st.diag.num_updates) == 1 and bool(st.diag.delayed[2]) and bool(st.diag.rerouted[0])


def test_inactive_agents_in_temporal_and_emergent_terms():
    cfg = SteamConfig(max_points=8, gamma_time=GT)
    pol = wrap(make_greedy_policy(beta=BETA), cfg)
    obs0 = make_obs(SCENE, POS, GOALS)
    # step 1: agent 2 (delayed) and agent 1 finished (inactive); no update until step 5.
    active = [True, False, False, True]
    obs1 = make_obs(SCENE, POS, GOALS, step=1, active=active)
    (l0, l1), _ = run_apply(pol, [obs0, obs1])
    np.testing.assert_allclose(l0, expected_logits(FORM), rtol=1e-5, atol=1e-5)
    expect = expected_logits(FORM, active=active, delayed=False)
    np.testing.assert_allclose(l1, expect, rtol=1e-5, atol=1e-5)
    # an inactive agent gets the inner logits exactly: no delay, no neighbours
    greedy = make_greedy_policy(beta=BETA)
    base, _ = greedy.apply(greedy.params, (), obs1, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(l1[1], np.asarray(base[1]))
    np.testing.assert_array_equal(l1[2], np.asarray(base[2]))
    # agent 0 no longer counts agent 1 (its only downhill neighbour): emergent adds exactly 0
    np.testing.assert_allclose(l1[0], [0, 2, 0, 0, -2], atol=1e-6)


def test_aged_delay_is_dropped_after_its_offset():
    for aging in (True, False):
        cfg = SteamConfig(spatial=False, emergent=False, temporal_aging=aging, max_points=8)
        pol = wrap(make_greedy_policy(beta=BETA), cfg)
        obs = [make_obs(SCENE, POS, GOALS, step=s) for s in range(4)]
        logits, st = run_apply(pol, obs)
        base = ref_greedy(SCENE, POS[2], ref_field(SCENE, GOALS[2]))
        for s in range(4):
            h = 2 - s if aging else 2
            expect = base + (ref_temporal(SCENE, POS[2], (6, 2), h) if h >= 1 else 0.0)
            np.testing.assert_allclose(logits[s][2], expect, rtol=1e-5, err_msg=f"aging={aging} step={s}")
        assert int(st.diag.num_updates) == 1  # no update between steps 0 and 3 (interval 5)
        if aging:  # dropped from step 2 on: h - (t - t_update) = 0 < 1
            np.testing.assert_allclose(logits[2][2], base)
            np.testing.assert_allclose(logits[3][2], base)
        else:
            assert logits[3][2][4] < base[4] - 1.0


def test_delay_follows_the_agent_between_updates():
    # J(p, v) is read at the current cell every step: after agent 2 moved one cell towards v = (6,2),
    # J(p, v) = 1 and h = 1 (aged), so lambda = 4/(1+eps) + 4/(1+eps).
    cfg = SteamConfig(spatial=False, emergent=False, max_points=8)
    pol = wrap(make_greedy_policy(beta=BETA), cfg)
    moved = [POS[0], POS[1], (6, 1), (6, 3)]
    (_, l1), _ = run_apply(pol, [make_obs(SCENE, POS, GOALS), make_obs(SCENE, moved, GOALS, step=1)])
    lam = 4.0 / (1 + EPS) + 4.0 / (1 + EPS)
    np.testing.assert_allclose(l1[2], [0.0, 0.0, 0.0, -2.0, 2.0 - lam], rtol=1e-5)


# ----------------------------------------------------------------- caps
# Two independent crossings side by side: agent 0 (row 2, left) and agent 2 (row 2, right) can each
# detour over row 0 (D = 4); agents 1 and 3 are in column corridors. Both points are at h = 2; the
# left one has the lower cell id, so it is earlier in the buffer.
TWIN = grid(["...........", ".#.#...#.#.", "...........", "##.#####.##", "##.#####.##"])
TWIN_POS = [(2, 0), (0, 2), (2, 10), (0, 8)]
TWIN_GOALS = [(2, 4), (4, 2), (2, 6), (4, 8)]


def test_max_rerouted_cap():
    obs = make_obs(TWIN, TWIN_POS, TWIN_GOALS)
    full = SteamConfig(temporal=False, emergent=False, max_points=8)
    capped = SteamConfig(temporal=False, emergent=False, max_points=8, max_rerouted=1)
    u = update_jit(full, make_params(full), obs)
    np.testing.assert_array_equal(u["point_agent"][:2], [0, 2])
    np.testing.assert_array_equal(u["rerouted"], [True, False, True, False])
    assert int(u["rerouted_dropped"]) == 0
    c = update_jit(capped, make_params(capped), obs)
    np.testing.assert_array_equal(c["rerouted"], [True, False, False, False])  # earliest point first
    assert int(c["rerouted_dropped"]) == 1
    np.testing.assert_array_equal(np.asarray(c["fields"][0]), np.asarray(u["fields"][0]))
    np.testing.assert_array_equal(np.asarray(c["fields"][2]), np.asarray(obs.fields[2]))  # static, bit for bit
    pen2 = np.zeros(TWIN.shape)
    pen2[2, 8] = 16.0
    np.testing.assert_array_equal(np.asarray(u["fields"][2]), ref_field(TWIN, TWIN_GOALS[2], pen2))


# Two corridors: pair A (agents 0, 1) meets at (1,3) at h = 2, pair B (agents 2, 3) at (3,3) at h = 3.
TWO_CORRIDORS = grid(["#########", ".........", "#########", ".........", "#########"])
TC_POS = [(1, 1), (1, 5), (3, 0), (3, 6)]
TC_GOALS = [(1, 8), (1, 0), (3, 8), (3, 0)]


def test_max_delayed_cap():
    obs = make_obs(TWO_CORRIDORS, TC_POS, TC_GOALS)
    greedy = make_greedy_policy(beta=BETA)
    base, _ = greedy.apply(greedy.params, (), obs, jax.random.PRNGKey(0))
    base = np.asarray(base)
    for cap, delayed in ((16, [True, False, True, False]), (1, [True, False, False, False])):
        cfg = SteamConfig(spatial=False, emergent=False, max_points=8, max_delayed=cap)
        u = update_jit(cfg, make_params(cfg), obs)
        np.testing.assert_array_equal(u["cover"], [True, False, True, False])  # lowest ids on ties
        assert int(u["overflow"]) == (1 if cap == 1 else 0)
        pol = wrap(greedy, cfg)
        (logits,), st = run_apply(pol, [obs])
        np.testing.assert_array_equal(np.asarray(st.diag.delayed), delayed)
        assert int(st.diag.delayed_overflow) == (1 if cap == 1 else 0)
        e = base.copy()
        e[0] += ref_temporal(TWO_CORRIDORS, TC_POS[0], (1, 3), 2)  # the most urgent (h = 2) keeps its slot
        if cap > 1:
            e[2] += ref_temporal(TWO_CORRIDORS, TC_POS[2], (3, 3), 3)
        np.testing.assert_allclose(logits, e, rtol=1e-5)


# ----------------------------------------------------------------- several penalties on one agent
# Agent 0 runs along row 2 of a 3x9 map from (2,0) to (2,8) through the goals of two parked agents
# at (2,2) and (2,6). Row 1 is open at columns 0, 2, 4, 6, 8. Avoiding (2,2) costs 12 moves instead
# of 8 (up at column 0, down at column 4): D = 4; avoiding (2,6) likewise: D = 4. The parked agents'
# probes never change (v = p). So agent 0 gets two penalties of 16; the path that avoids both
# (row 0 all the way) costs 12, so J_0(2,0) = 12.
ROW = grid([".........", ".#.#.#.#.", "........."])


def test_several_penalties_on_one_agent():
    obs = make_obs(ROW, [(2, 0), (2, 2), (2, 6)], [(2, 8), (2, 2), (2, 6)])
    cfg = SteamConfig(temporal=False, emergent=False, max_points=8)
    u = update_jit(cfg, make_params(cfg), obs)
    pts = u["points"]
    v = np.asarray(pts.valid)
    assert v.sum() == 2
    np.testing.assert_array_equal(np.asarray(pts.h)[v], [2, 6])
    np.testing.assert_array_equal(np.asarray(u["point_agent"])[v], [0, 0])
    np.testing.assert_array_equal(np.asarray(u["point_detour"])[v], [4.0, 4.0])
    pen = np.zeros(ROW.shape)
    pen[2, 2] = pen[2, 6] = 16.0
    np.testing.assert_array_equal(np.asarray(u["penalties"][0]), pen)
    f0 = np.asarray(u["fields"][0])
    assert f0[2, 0] == 12.0
    np.testing.assert_array_equal(f0, ref_field(ROW, (2, 8), pen))
    # the same (agent, vertex) named by several points is penalised once (scatter-max, a set S_i)
    p2 = spatial.penalty_weights(1, ROW.shape, jnp.array([0, 0, 0]), jnp.array([[2, 2], [2, 2], [2, 6]]),
                                 jnp.array([16.0, 16.0, 9.0]), jnp.array([True, True, True]))
    assert float(p2[0, 2, 2]) == 16.0 and float(p2[0, 2, 6]) == 9.0 and float(p2.sum()) == 25.0


# ----------------------------------------------------------------- swap probes
# A loop: rows 0 and 2 joined at columns 0 and 8. Agent 0 (2,1) -> (2,7), agent 1 (2,6) -> (2,2):
# they swap (2,3) <-> (2,4) at h = 3. Agent 0 probes (2,4), the vertex IT would enter (detour over
# row 0: 14 moves instead of 6, D = 8); agent 1 probes (2,3) (16 instead of 4, D = 12). Agent 0 has
# the smaller D and gets pen 64 at (2,4), not at (2,3).
LOOP = grid([".........", ".#######.", "........."])


def test_swap_probes_use_each_agents_own_vertex():
    obs = make_obs(LOOP, [(2, 1), (2, 6)], [(2, 7), (2, 2)])
    cfg = SteamConfig(temporal=False, emergent=False, detect_swaps=True, max_points=8)
    u = update_jit(cfg, make_params(cfg), obs)
    pts = u["points"]
    assert int(pts.num_found) == 1 and bool(pts.swap[0]) and int(pts.h[0]) == 3
    np.testing.assert_array_equal(pts.cells[0], [[2, 4], [2, 3]])
    np.testing.assert_array_equal(u["changed"][0], [True, True])
    np.testing.assert_array_equal(u["detour"][0], [8.0, 12.0])
    assert int(u["point_agent"][0]) == 0
    pen = np.zeros(LOOP.shape)
    pen[2, 4] = 64.0
    np.testing.assert_array_equal(np.asarray(u["penalties"][0]), pen)
    np.testing.assert_array_equal(np.asarray(u["fields"][0]), ref_field(LOOP, (2, 7), pen))
    # vertex-only detection does not see it at all
    cfg_v = SteamConfig(temporal=False, emergent=False, max_points=8)
    assert int(update_jit(cfg_v, make_params(cfg_v), obs)["points"].num_found) == 0


# ----------------------------------------------------------------- the pairing limit
# Open 5x5 grid, every agent's goal is the centre (a hand scene; pogema goals are distinct): agents
# 0-3 start next to it, agents 4 (0,2) and 5 (2,0) two cells away. At h = 1 agents 0-3 are on the
# centre (6 pairs); at h = 2 all six are (15 pairs). A window of 4 forms 0+1+2+3+3+3 = 12 of the 15.
CROWD_POS = [(1, 2), (3, 2), (2, 1), (2, 3), (0, 2), (2, 0)]


def _brute_pairs(paths):
    paths = np.asarray(paths)
    return {(i, j, h) for h in range(1, paths.shape[1]) for i, j in itertools.combinations(range(len(paths)), 2)
            if (paths[i, h] == paths[j, h]).all()}


@pytest.mark.parametrize("group, k", [(4, 32), (4, 10), (6, 32), (6, 10)])
def test_pairing_limit_counts_unformed_pairs(group, k):
    obst = np.zeros((5, 5), bool)
    obs = make_obs(obst, CROWD_POS, [(2, 2)] * 6)
    paths = predict.predict_paths(obs.fields, obs.obstacles, obs.positions, 2)
    pts = jax.jit(predict.congestion_points, static_argnums=(2, 3, 4, 5))(paths, obs.active, 5, k, False, group)
    expect = _brute_pairs(paths)
    assert len(expect) == 21
    paired = 18 if group == 4 else 21
    assert int(pts.num_found) == 21 and int(pts.num_paired) == paired
    assert int(pts.unpaired) == 21 - paired
    assert int(pts.overflow) == max(paired - k, 0)
    v = np.asarray(pts.valid)
    assert int(v.sum()) + int(pts.overflow) + int(pts.unpaired) == int(pts.num_found)
    got = {(int(a), int(b), int(h)) for (a, b), h in zip(np.asarray(pts.agents)[v], np.asarray(pts.h)[v])}
    assert got <= expect and len(got) == min(paired, k)
    if (group, k) != (4, 10):
        return
    # the wrapper reports them (one setting: unpaired and overflow both nonzero)
    cfg = SteamConfig(spatial=False, emergent=False, horizon=2, max_points=k, pair_group=group)
    (_,), st = run_apply(wrap(make_greedy_policy(), cfg), [obs])
    assert int(st.diag.unpaired) == 21 - paired and int(st.diag.total_unpaired) == 21 - paired
    assert int(st.diag.overflow) == max(paired - k, 0)


# ----------------------------------------------------------------- repeated pairs in the cover
def _cover(edges, n, k=48, limit=10):
    buf = np.zeros((k, 2), np.int32)
    buf[: len(edges)] = edges
    c, exact = min_vertex_cover_jit(jnp.asarray(buf), jnp.asarray(np.arange(k) < len(edges)), num_nodes=n,
                                    exact_limit=limit)
    return np.asarray(c), bool(exact)


def test_cover_on_repeated_pairs_spider():
    # A centre and 6 two-edge arms (13 vertices, 12 edges): the optimum takes the 6 middle vertices.
    edges = [(0, 1 + 2 * k) for k in range(6)] + [(1 + 2 * k, 2 + 2 * k) for k in range(6)]
    once = _cover(np.array(edges), 13)
    twice = _cover(np.array(edges * 2), 13)  # each pair listed at two offsets
    flipped = _cover(np.array(edges + [(b, a) for a, b in edges]), 13)  # and in either order
    for c, exact in (once, twice, flipped):
        assert exact and c.sum() == 6
        np.testing.assert_array_equal(np.nonzero(c)[0], [1, 3, 5, 7, 9, 11])


def test_cover_solves_a_full_kernel_exactly():
    """A kernel of exactly L vertices with all L (L - 1) / 2 edges (the most the enumeration's rows hold),
    each pair listed twice and in both orders, plus a leaf: K_L needs L - 1 vertices, the leaf its
    neighbour; the same at L = 4 and 6, and one edge short of complete."""
    for limit in (4, 6):
        full = [(i, j) for i in range(limit) for j in range(i + 1, limit)]
        edges = full + [(j, i) for i, j in full] + [(limit, limit + 1)]  # the leaf pair is apart
        cover, exact = _cover(np.array(edges), limit + 2, k=96, limit=limit)
        assert exact and cover.sum() == limit - 1 + 1 and cover[:limit].sum() == limit - 1
        short, exact = _cover(np.array(full[1:]), limit, k=96, limit=limit)  # edge (0, 1) missing
        assert exact and short.sum() == brute_force_cover_size(np.array(full[1:]), limit) == limit - 2
        assert all(short[i] or short[j] for i, j in full[1:])


def test_cover_ignores_repetition_on_random_graphs():
    rng = np.random.default_rng(12)
    for _ in range(25):
        n = 14
        e = rng.integers(0, n, size=(int(rng.integers(4, 16)), 2))
        e = e[e[:, 0] != e[:, 1]]
        if len(e) == 0:
            continue
        rep = np.concatenate([e, e[rng.permutation(len(e))][:, ::-1], e[: len(e) // 2]])
        c1, x1 = _cover(e, n, 64, 6)
        c2, x2 = _cover(rep[rng.permutation(len(rep))], n, 64, 6)
        assert x1 == x2 and c1.sum() == c2.sum(), (e.tolist(), c1, c2)


def test_repeated_pair_keeps_the_earliest_offset():
    # Agents 0 and 1 share the goal (1,4) of a corridor (hand scene): 0 arrives at h = 3, 1 at h = 4,
    # then both stay, so the pair (0,1) is listed at h = 4, 5, 6. One edge; the delayed agent's point
    # is its earliest one, h = 4.
    obst = grid(["#########", ".........", "#########"])
    obs = make_obs(obst, [(1, 1), (1, 8)], [(1, 4), (1, 4)])
    cfg = SteamConfig(spatial=False, emergent=False, horizon=6, max_points=8)
    u = update_jit(cfg, make_params(cfg), obs)
    v = np.asarray(u["points"].valid)
    np.testing.assert_array_equal(np.asarray(u["points"].h)[v], [4, 5, 6])
    np.testing.assert_array_equal(u["cover"], [True, False])
    assert int(u["h"][0]) == 4
    np.testing.assert_array_equal(u["cell"][0], [1, 4])


# ----------------------------------------------------------------- parked agents (on_target='nothing')
# Agent 0 stands on its goal (1,4) in a corridor; agent 1 (1,1) -> (1,8) must pass it at h = 3.
# Nobody can avoid the point. 'include': the point is kept and the cover must take the mover (agent
# 0's delay would be zero for every action); 'exclude': parked agents take part in no point.
CORRIDOR = grid(["#########", ".........", "#########"])


@pytest.mark.parametrize("mode", ["include", "exclude"])
def test_parked_agents(mode):
    obs = make_obs(CORRIDOR, [(1, 4), (1, 1)], [(1, 4), (1, 8)])
    cfg = SteamConfig(spatial=False, emergent=False, max_points=8, parked_agents=mode)
    u = update_jit(cfg, make_params(cfg), obs)
    greedy = make_greedy_policy(beta=BETA)
    base = np.asarray(greedy.apply(greedy.params, (), obs, jax.random.PRNGKey(0))[0])
    (logits,), st = run_apply(wrap(greedy, cfg), [obs])
    np.testing.assert_array_equal(u["parked"], [True, False])
    if mode == "include":
        assert int(u["points"].num_found) == 1 and bool(u["residual"][0])
        np.testing.assert_array_equal(u["cover"], [False, True])
        np.testing.assert_array_equal(np.asarray(st.diag.delayed), [False, True])
        np.testing.assert_array_equal(st.diag.delay_cell[1], [1, 4])
        e = base.copy()
        e[1] += ref_temporal(CORRIDOR, (1, 1), (1, 4), 3)
        np.testing.assert_allclose(logits, e, rtol=1e-5)
        assert logits[1][4] < base[1][4] - 1.0  # the mover really is delayed
    else:
        assert int(u["points"].num_found) == 0
        np.testing.assert_array_equal(logits, base)


def test_cover_with_forbidden_vertices():
    # path 0-1-2-3: the optimum {1, 2}; with 1 forbidden, 0 and 2 are forced: {0, 2}.
    e = np.array([[0, 1], [1, 2], [2, 3]])
    buf = np.zeros((8, 2), np.int32)
    buf[:3] = e
    valid = jnp.asarray(np.arange(8) < 3)
    forb = jnp.array([False, True, False, False])
    c, exact = min_vertex_cover_jit(jnp.asarray(buf), valid, num_nodes=4, exact_limit=0, forbidden=forb)
    assert bool(exact)
    np.testing.assert_array_equal(np.asarray(c), [True, False, True, False])


# ----------------------------------------------------------------- the full horizon
def test_full_horizon_resolution_and_episode_bound():
    # A 1x40 corridor: two agents meet at h = 18, beyond H = 16.
    obst = np.zeros((1, 40), bool)
    obs = make_obs(obst, [(0, 0), (0, 36)], [(0, 39), (0, 0)])
    assert SteamConfig(horizon="full").resolved_horizon((1, 40)) == 39
    assert SteamConfig(horizon="full", episode_steps=20).resolved_horizon((1, 40)) == 20
    assert SteamConfig(horizon="full").resolved_horizon((5, 5)) == 24
    c16 = SteamConfig(spatial=False, emergent=False, max_points=4, horizon=16)
    assert int(update_jit(c16, make_params(c16), obs)["points"].num_found) == 0
    full = SteamConfig(spatial=False, emergent=False, max_points=4, horizon="full")
    u = update_jit(full, make_params(full), obs)
    assert int(u["points"].num_found) == 1 and int(u["points"].h[0]) == 18
    np.testing.assert_array_equal(u["points"].cells[0, 0], [0, 18])
    # the meeting lies beyond the episode when fewer than 18 steps are left
    short = SteamConfig(spatial=False, emergent=False, max_points=4, horizon="full", episode_steps=30)
    # ... and an episode that outlives episode_steps (a mismatched config) falls back to the static H
    for step, found in ((12, 1), (13, 0), (29, 0), (30, 1)):
        assert int(update_jit(short, make_params(short), obs.replace(step=jnp.int32(step)))["points"].num_found) == found


# ----------------------------------------------------------------- lifelong: a goal change
def test_goal_change_drops_exactly_that_agents_corrections():
    cfg = SteamConfig(emergent=False, max_points=8, on_target="restart")  # goals change only when lifelong
    greedy = make_greedy_policy(beta=BETA)
    pol = wrap(greedy, cfg)
    goals1 = [(0, 4)] + GOALS[1:]  # step 1: agent 0 (re-routed) gets a new goal
    goals2 = [(0, 4), GOALS[1], (6, 1), GOALS[3]]  # step 2: agent 2 (delayed) too
    obs = [make_obs(SCENE, POS, GOALS, 0), make_obs(SCENE, POS, goals1, 1), make_obs(SCENE, POS, goals2, 2),
           make_obs(SCENE, POS, goals2, 5)]
    logits, st = run_apply(pol, obs)
    corr0 = ref_greedy(SCENE, POS[0], ref_field(SCENE, GOALS[0], PEN0))
    static = lambda i, g: ref_greedy(SCENE, POS[i], ref_field(SCENE, g))  # noqa: E731
    delay = lambda h: ref_temporal(SCENE, POS[2], (6, 2), h)  # noqa: E731
    np.testing.assert_allclose(logits[0][0], corr0, rtol=1e-5)
    np.testing.assert_allclose(logits[0][2], static(2, GOALS[2]) + delay(2), rtol=1e-5)
    # step 1: agent 0 sees the static field of its new goal; agent 2 keeps its (aged) delay
    np.testing.assert_allclose(logits[1][0], static(0, (0, 4)), rtol=1e-5)
    np.testing.assert_allclose(logits[1][2], static(2, GOALS[2]) + delay(1), rtol=1e-5)
    np.testing.assert_allclose(logits[1][1], static(1, GOALS[1]), rtol=1e-5)
    # step 2: agent 2's goal changed too (its delay would have aged out at this step anyway; the
    # next test drops a delay that is still live)
    np.testing.assert_allclose(logits[2][2], static(2, (6, 1)), rtol=1e-5)
    # step 5: the update uses the new goals. Agent 0 now goes up (no conflict, not re-routed);
    # agent 2 heads for (6,1), where agent 3 passes at h = 3: agent 2 is delayed there.
    d = st.diag
    np.testing.assert_array_equal(np.asarray(st.goals), goals2)
    assert int(d.num_updates) == 2 and int(d.update_step) == 5
    np.testing.assert_array_equal(np.asarray(d.rerouted), [False] * 4)
    np.testing.assert_array_equal(np.asarray(d.delayed), [False, False, True, False])
    np.testing.assert_array_equal(np.asarray(d.delay_cell[2]), [6, 1])
    assert int(d.delay_h[2]) == 3
    np.testing.assert_allclose(logits[3][0], static(0, (0, 4)), rtol=1e-5)
    np.testing.assert_allclose(logits[3][2], static(2, (6, 1)) + ref_temporal(SCENE, POS[2], (6, 1), 3), rtol=1e-5)


def test_goal_change_drops_a_live_delay():
    # With a delay still live (h = 2 at step 0, aged to 1 at step 1), changing only agent 2's goal
    # at step 1 removes its delay and nothing else.
    cfg = SteamConfig(spatial=False, emergent=False, max_points=8, on_target="restart")
    pol = wrap(make_greedy_policy(beta=BETA), cfg)
    goals1 = GOALS[:2] + [(6, 1), GOALS[3]]
    (l0, l1), _ = run_apply(pol, [make_obs(SCENE, POS, GOALS, 0), make_obs(SCENE, POS, goals1, 1)])
    np.testing.assert_allclose(l1[2], ref_greedy(SCENE, POS[2], ref_field(SCENE, (6, 1))), rtol=1e-5)
    for i in (0, 1, 3):
        np.testing.assert_allclose(l1[i], ref_greedy(SCENE, POS[i], ref_field(SCENE, GOALS[i])), rtol=1e-5)


def test_cli_and_build_arm_bound_the_full_horizon_by_the_episode():
    from steam_jax import cli, env, evaluation

    p = cli.build_parser()
    a = p.parse_args(["eval", "--benchmark", "mazes", "--steam", "--steam-horizon", "full", "--max-steps", "64",
                      "--steam-field", "enter", "--steam-parked", "exclude", "--steam-pair-group", "6"])
    c = cli._steam_config(a)
    assert (c.horizon, c.episode_steps, c.corrected_field, c.parked_agents, c.pair_group) == ("full", 64, "enter", "exclude", 6)
    d = cli._steam_config(p.parse_args(["eval", "--benchmark", "mazes", "--steam", "--steam-horizon", "12"]))
    assert d.horizon == 12 and d.corrected_field == SteamConfig().corrected_field  # unset flags keep the defaults
    with pytest.raises(SystemExit):
        p.parse_args(["eval", "--benchmark", "mazes", "--steam-horizon", "fulll"])
    arm = evaluation.Arm("g", "greedy", steam=SteamConfig(horizon="full"))
    pol = evaluation.build_arm(arm, env.EnvConfig(max_episode_steps=256)).policy
    assert pol.config.episode_steps == 256 and pol.episode_steps == 256
    with pytest.raises(ValueError, match="horizon"):
        SteamConfig(horizon="whole")
    with pytest.raises(ValueError, match="parked_agents"):
        SteamConfig(parked_agents="ignore")
    with pytest.raises(ValueError, match="corrected_field"):
        SteamConfig(corrected_field="both")
    with pytest.raises(ValueError, match="pair_group"):
        SteamConfig(pair_group=1)


# ----------------------------------------------------------------- on_target='finish': arrivals leave the map
# Corridor row 1 of a 3x9 map. Agent 0 (1,1) -> goal (1,3) arrives at h = 2; agent 1 (1,0) -> (1,8) passes
# (1,3) at h = 3. Under 'nothing' agent 0 stays on its goal in the prediction: a point at ((1,3), h = 3).
# Under 'finish' POGEMA removes agent 0 at the end of step 2, so agent 1 meets nobody. An agent still
# holds its goal at the arrival offset itself: agent 2 (1,5) -> (1,3) arrives at h = 2 where agent 3
# (1,1) -> (1,8) is at h = 2, a point under both rules.
def test_finish_removes_predicted_arrivals():
    pass_by = make_obs(CORRIDOR, [(1, 1), (1, 0)], [(1, 3), (1, 8)])
    paths = predict.predict_paths(pass_by.fields, pass_by.obstacles, pass_by.positions, 10)
    np.testing.assert_array_equal(predict.arrival_offsets(paths, pass_by.goals), [2, 8])
    np.testing.assert_array_equal(predict.arrival_offsets(paths[:, :5], pass_by.goals), [2, 4])  # not within H = 4
    meet = make_obs(CORRIDOR, [(1, 5), (1, 1)], [(1, 3), (1, 8)])
    for on_target, found in (("nothing", 1), ("restart", 1), ("finish", 0)):
        cfg = SteamConfig(spatial=False, emergent=False, max_points=8, on_target=on_target)
        u = update_jit(cfg, make_params(cfg), pass_by)
        assert int(u["points"].num_found) == found
        if found:
            assert int(u["points"].h[0]) == 3 and u["points"].cells[0, 0].tolist() == [1, 3]
        v = update_jit(cfg, make_params(cfg), meet)
        assert int(v["points"].num_found) == 1 and int(v["points"].h[0]) == 2
        np.testing.assert_array_equal(v["points"].agents[0], [0, 1])
        np.testing.assert_array_equal(v["points"].cells[0], [[1, 3], [1, 3]])


def test_on_target_is_the_envs():
    from steam_jax import env, evaluation, runner, tasks

    with pytest.raises(ValueError, match="on_target"):
        SteamConfig(on_target="vanish")
    cfg = SteamConfig(on_target="finish", episode_steps=8)
    pol = wrap(make_greedy_policy(), cfg)
    assert pol.on_target == "finish"
    task = tasks.make_task(CORRIDOR, [(1, 1), (1, 0)], [(1, 3), (1, 8)])
    with pytest.raises(ValueError, match="on_target='finish'.*on_target='nothing'"):
        runner.rollout(env.EnvConfig("soft", "nothing", 8), pol, pol.params, task, jax.random.PRNGKey(0))
    assert wrap(make_greedy_policy(), SteamConfig(spatial=False, temporal=False)).on_target is None  # predicts nothing
    with pytest.raises(ValueError, match="on_target"):
        wrap(pol, SteamConfig(episode_steps=8))  # an inner wrap built for another rule
    built = evaluation.build_arm(evaluation.Arm("g", "greedy", steam=SteamConfig()), env.EnvConfig("soft", "finish", 8)).policy
    assert built.config.on_target == built.on_target == "finish"
    out = runner.rollout(env.EnvConfig("soft", "finish", 8), built, built.params, task, jax.random.PRNGKey(0))
    assert float(out.metrics["ISR"]) == 1.0
