"""Hand-built scenes for each STEAM module (hand-computed expectations) and the vertex cover."""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import cost2go
from steam_jax.policies.greedy import make_greedy_policy
from steam_jax.steam import SteamConfig, congestion_update, make_params, wrap
from steam_jax.steam import emergent, predict, spatial
from steam_jax.steam.vertex_cover import brute_force_cover_size, milp_cover_size, min_vertex_cover_jit
from steam_jax.types import Observation

EPS = 1e-3
update_jit = jax.jit(congestion_update, static_argnums=0)
paths_jit = jax.jit(predict.predict_paths, static_argnums=3)
points_jit = jax.jit(predict.congestion_points, static_argnums=(2, 3, 4))
probe_jit = jax.jit(spatial.probe)


def grid(rows):
    return jnp.asarray(np.array([[c == "#" for c in r] for r in rows]))


def make_obs(obstacles, positions, goals, step=0, fields=None):
    positions = jnp.asarray(positions, jnp.int32)
    goals = jnp.asarray(goals, jnp.int32)
    n = positions.shape[0]
    if fields is None:
        fields = cost2go.distance_fields(obstacles, goals)
    return Observation(
        obstacles=obstacles,
        positions=positions,
        goals=goals,
        fields=fields,
        active=jnp.ones((n,), bool),
        last_actions=jnp.full((n,), -1, jnp.int32),
        step=jnp.int32(step),
    )


# ---------------------------------------------------------------- spatial: a crossing with a detour
CROSSING = grid(
    [
        ".....",
        ".#.#.",
        ".....",
        "##.##",
        "##.##",
    ]
)
# agent 0 runs along row 2 (2,0) -> (2,4); agent 1 down column 2 (0,2) -> (4,2); both at (2,2) at h=2.
CROSS_POS = [[2, 0], [0, 2]]
CROSS_GOALS = [[2, 4], [4, 2]]


def test_prediction_crossing_single_point():
    obs = make_obs(CROSSING, CROSS_POS, CROSS_GOALS)
    paths = paths_jit(obs.fields, obs.obstacles, obs.positions, 6)
    np.testing.assert_array_equal(paths[0, :5], [[2, 0], [2, 1], [2, 2], [2, 3], [2, 4]])
    np.testing.assert_array_equal(paths[0, 5:], [[2, 4], [2, 4]])  # stays at its goal
    np.testing.assert_array_equal(paths[1, :5], [[0, 2], [1, 2], [2, 2], [3, 2], [4, 2]])
    pts = points_jit(paths, obs.active, 5, 4, False)
    assert int(pts.num_found) == 1 and int(pts.overflow) == 0
    np.testing.assert_array_equal(pts.valid, [True, False, False, False])
    np.testing.assert_array_equal(pts.agents[0], [0, 1])
    np.testing.assert_array_equal(pts.cells[0], [[2, 2], [2, 2]])
    assert int(pts.h[0]) == 2 and not bool(pts.swap[0])


def test_spatial_crossing_intervention_on_smaller_detour():
    cfg = SteamConfig(temporal=False, emergent=False, max_points=4)
    obs = make_obs(CROSSING, CROSS_POS, CROSS_GOALS)
    u = update_jit(cfg, make_params(cfg), obs)
    # agent 1 cannot avoid (2,2) (the column is a corridor): unchanged; agent 0 detours over row 0:
    # 8 moves instead of 4 -> D = 4, phi = 16.
    np.testing.assert_array_equal(u["changed"][0], [True, False])
    assert float(u["detour"][0, 0]) == 4.0
    assert bool(u["point_spatial"][0]) and int(u["point_agent"][0]) == 0
    assert float(u["point_detour"][0]) == 4.0
    pen = np.asarray(u["penalties"])
    assert pen[0, 2, 2] == 16.0 and pen.sum() == 16.0
    np.testing.assert_array_equal(u["rerouted"], [True, False])
    f = np.asarray(u["fields"])
    assert f[0, 2, 0] == 8.0 and f[0, 1, 0] == 7.0 and f[0, 2, 1] == 9.0  # detour beats 3 + 16
    np.testing.assert_array_equal(f[1], np.asarray(obs.fields[1]))  # untouched agent: bit-identical
    # The wrapped greedy policy sees the corrected field: agent 0 now goes up, not right.
    pol = wrap(make_greedy_policy(beta=2.0), cfg)
    st = jax.jit(pol.init)(pol.params, obs, jax.random.PRNGKey(0))
    logits, st = jax.jit(pol.apply)(pol.params, st, obs, jax.random.PRNGKey(0))
    np.testing.assert_allclose(logits[0], [0.0, 2.0, 0.0, 0.0, -2.0])
    assert int(st.diag.num_updates) == 1 and bool(st.diag.rerouted[0])


def test_spatial_equal_length_alternative_gives_zero_detour():
    # Open 2x3 grid: (0,0) -> (1,2) has two shortest routes, one of them avoids (0,1).
    obst = grid(["...", "..."])
    changed, detour = probe_jit(
        obst,
        cost2go.distance_fields(obst, jnp.array([[1, 2]], jnp.int32)),
        jnp.array([[0, 0]], jnp.int32),
        jnp.array([[1, 2]], jnp.int32),
        jnp.array([0], jnp.int32),
        jnp.array([[0, 1]], jnp.int32),
        jnp.array([True]),
        jnp.float32(1e4),
    )
    # (0,0) -> (1,2) is 3 moves with or without (0,1): the path "changes" with D = 0 and phi(0) = 0.
    assert bool(changed[0]) and float(detour[0]) == 0.0
    assert float(spatial.phi(detour, 1.0, "square")[0]) == 0.0


def test_probe_lambda_bounds_path_change_and_goal_probe():
    obst = grid(["....."])  # a 1x5 corridor: no alternative at all
    f = cost2go.distance_fields(obst, jnp.array([[0, 4]], jnp.int32))
    args = (jnp.array([[0, 0]], jnp.int32), jnp.array([[0, 4]], jnp.int32), jnp.array([0], jnp.int32))
    for cell in ([0, 2], [0, 4]):  # a corridor cell, the goal itself
        changed, detour = probe_jit(obst, f, *args, jnp.array([cell], jnp.int32), jnp.array([True]), jnp.float32(50.0))
        assert not bool(changed[0]) and float(detour[0]) == 50.0
    # With Lambda smaller than the detour the path does not change (detour 4 on the crossing).
    obs = make_obs(CROSSING, CROSS_POS, CROSS_GOALS)
    for lam, expect in ((3.0, False), (4.0, False), (4.5, True)):
        ch, _ = probe_jit(
            CROSSING, obs.fields, obs.positions, obs.goals, jnp.array([0]), jnp.array([[2, 2]]), jnp.array([True]), jnp.float32(lam)
        )
        assert bool(ch[0]) is expect, lam


def test_choose_interventions_smaller_detour_and_ties():
    changed = jnp.array([[True, True], [True, True], [False, True], [False, False]])
    detour = jnp.array([[5.0, 2.0], [3.0, 3.0], [1.0, 9.0], [1.0, 1.0]])
    sp, choice = spatial.choose_interventions(changed, detour)
    np.testing.assert_array_equal(sp, [True, True, True, False])
    np.testing.assert_array_equal(choice[:3], [1, 0, 1])


# --------------------------------------------------------------- temporal: a one-cell corridor
CORRIDOR = grid(["#########", ".........", "#########"])


def test_temporal_corridor_head_on():
    # agent 0 (1,1) -> (1,8), agent 1 (1,7) -> (1,0): both predicted at (1,4) at h = 3.
    cfg = SteamConfig(spatial=False, emergent=False, max_points=8)
    obs = make_obs(CORRIDOR, [[1, 1], [1, 7]], [[1, 8], [1, 0]])
    u = update_jit(cfg, make_params(cfg), obs)
    pts = u["points"]
    assert int(pts.num_found) == 1
    np.testing.assert_array_equal(pts.cells[0, 0], [1, 4])
    assert int(pts.h[0]) == 3
    assert not bool(u["point_spatial"][0]) and bool(u["residual"][0])  # nobody can avoid it
    np.testing.assert_array_equal(u["cover"], [True, False])  # one agent covers the pair (lowest id)
    assert int(u["slot"][0]) == 0 and int(u["slot"][1]) == -1
    pol = wrap(make_greedy_policy(beta=2.0), cfg)
    key = jax.random.PRNGKey(0)
    st = jax.jit(pol.init)(pol.params, obs, key)
    base, _ = make_greedy_policy(beta=2.0).apply({"beta": 2.0}, (), obs, key)
    logits, st = jax.jit(pol.apply)(pol.params, st, obs, key)
    lam = 4.0 / (3 + EPS) + 4.0 / (3 + EPS)  # h = 3, J(p, v) = 3
    expect = np.asarray(base).copy()
    expect[0, 4] -= lam  # only "right" makes progress towards (1,4); wait, left, up, down untouched
    np.testing.assert_allclose(logits, expect, rtol=1e-6)
    # One step later, without an update: h is aged to 2, J(p, v) still 3 (the agent waited).
    obs1 = obs.replace(step=jnp.int32(1))
    logits1, st = jax.jit(pol.apply)(pol.params, st, obs1, key)
    lam1 = 4.0 / (2 + EPS) + 4.0 / (3 + EPS)
    np.testing.assert_allclose(logits1[0, 4], base[0, 4] - lam1, rtol=1e-6)
    np.testing.assert_allclose(logits1[0, :4], base[0, :4])
    assert int(st.diag.num_updates) == 1
    # gamma values are traced params: doubling gamma_dist changes lambda accordingly.
    params = {**pol.params, "steam": pol.params["steam"].replace(gamma_dist=jnp.float32(8.0))}
    st2 = jax.jit(pol.init)(params, obs, key)
    logits2, _ = jax.jit(pol.apply)(params, st2, obs, key)
    np.testing.assert_allclose(logits2[0, 4], base[0, 4] - (4.0 / (3 + EPS) + 8.0 / (3 + EPS)), rtol=1e-6)


def test_swap_detection_odd_distance():
    # distance 5 between the agents: no shared vertex, but a predicted edge swap at h = 3.
    obs = make_obs(CORRIDOR, [[1, 1], [1, 6]], [[1, 8], [1, 0]])
    paths = paths_jit(obs.fields, obs.obstacles, obs.positions, 8)
    assert int(points_jit(paths, obs.active, 9, 8, False).num_found) == 0
    pts = points_jit(paths, obs.active, 9, 8, True)
    assert int(pts.num_found) == 1 and bool(pts.swap[0]) and int(pts.h[0]) == 3
    np.testing.assert_array_equal(pts.cells[0], [[1, 4], [1, 3]])  # the vertex each agent would enter


def test_points_buffer_earliest_first_and_overflow():
    # Agent 0 parked on its goal in a row that four others cross: many points; K = 2 keeps the earliest.
    obst = grid(["........"])
    obs = make_obs(obst, [[0, 3], [0, 0], [0, 1], [0, 6], [0, 7]], [[0, 3], [0, 7], [0, 6], [0, 0], [0, 1]])
    paths = paths_jit(obs.fields, obs.obstacles, obs.positions, 8)
    full = points_jit(paths, obs.active, 8, 64, False)
    pts = points_jit(paths, obs.active, 8, 2, False)
    n_all = int(full.num_found)
    assert n_all > 2 and int(pts.overflow) == n_all - 2
    hs = np.asarray(full.h)[: n_all]
    assert np.all(np.diff(hs) >= 0)
    np.testing.assert_array_equal(pts.h, hs[:2])
    np.testing.assert_array_equal(pts.agents, np.asarray(full.agents)[:2])
    # an inactive agent takes part in no point
    inactive = obs.active.at[0].set(False)
    p2 = points_jit(paths, inactive, 8, 64, False)
    assert not np.any(np.asarray(p2.agents)[np.asarray(p2.valid)] == 0)


# --------------------------------------------------------------- emergent: a crowd on a cell
def test_emergent_crowd_exact_penalty():
    obst = jnp.zeros((7, 7), bool)
    pos = [[3, 3], [3, 1], [1, 3], [3, 5], [2, 2], [6, 6]]
    goals = [[3, 6], [3, 5], [6, 3], [3, 4], [0, 0], [4, 2]]
    obs = make_obs(obst, pos, goals)
    counts = jax.jit(emergent.density_counts, static_argnums=4)(obst, obs.positions, obs.active, obs.fields, 2)
    # agent 0's successors: wait (3,3), up (2,3), down (4,3), left (3,2), right (3,4).
    # agents 1, 2 are attracted by every one, agent 3 only by (3,4), agent 4 by none, agent 5 is out of
    # the window (Chebyshev distance 3 > 2).
    np.testing.assert_array_equal(counts[0], [2, 2, 2, 2, 3])
    cfg = SteamConfig(spatial=False, temporal=False, window=2)
    pol = wrap(make_greedy_policy(beta=2.0), cfg)
    key = jax.random.PRNGKey(0)
    logits, _ = jax.jit(pol.apply)(pol.params, jax.jit(pol.init)(pol.params, obs, key), obs, key)
    # greedy logits of agent 0: [0, -2, -2, -2, 2]; sigma = 1.6; penalty 0.3 * 1.6 * count.
    np.testing.assert_allclose(logits[0], [-0.96, -2.96, -2.96, -2.96, 2.0 - 1.44], rtol=1e-6)


def test_density_counts_match_their_definition_on_random_scenes():
    """count_i(a) = #{j != i active in i's Chebyshev window, i active: J_j(next(p_i, a)) < J_j(p_j)}, by loops,
    on random maps with walls (a blocked move stays), inactive agents and unreachable (+inf) fields."""
    from steam_jax import cost2go

    rng = np.random.default_rng(3)
    fn = jax.jit(emergent.density_counts, static_argnums=4)
    total = 0
    for trial in range(6):
        h, w, n, r = int(rng.integers(5, 12)), int(rng.integers(5, 12)), int(rng.integers(2, 12)), int(rng.integers(1, 4))
        obst = rng.random((h, w)) < 0.25
        free = np.argwhere(~obst)
        pick = free[rng.choice(len(free), size=min(2 * n, len(free)), replace=False)]
        n = len(pick) // 2
        pos, goals = pick[:n], pick[n:2 * n]
        fields = np.asarray(cost2go.distance_fields(jnp.asarray(obst), jnp.asarray(goals)))
        fields = fields + rng.integers(0, 3, size=fields.shape) * (trial % 2)  # not only BFS fields
        active = rng.random(n) < 0.8
        got = np.asarray(fn(jnp.asarray(obst), jnp.asarray(pos), jnp.asarray(active), jnp.asarray(fields, jnp.float32), r))
        want = np.zeros((n, 5), np.int32)
        for i in range(n):
            for a, (dr, dc) in enumerate([(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)]):
                u = (pos[i, 0] + dr, pos[i, 1] + dc)
                if not (0 <= u[0] < h and 0 <= u[1] < w) or obst[u]:
                    u = tuple(pos[i])
                for j in range(n):
                    near = max(abs(pos[i, 0] - pos[j, 0]), abs(pos[i, 1] - pos[j, 1])) <= r
                    own = fields[j, pos[j, 0], pos[j, 1]]
                    if j != i and active[i] and active[j] and near and np.isfinite(own) and fields[j][u] < own:
                        want[i, a] += 1
        np.testing.assert_array_equal(got, want, err_msg=f"trial {trial}")
        total += want.sum()
    assert total > 20  # the scenes do hold neighbours pulled downhill


def test_finite_std_ignores_minus_inf():
    x = jnp.array([[0.0, -2.0, -jnp.inf, 2.0, 0.0]])
    np.testing.assert_allclose(emergent.finite_std(x), [np.std([0.0, -2.0, 2.0, 0.0])], rtol=1e-6)


# --------------------------------------------------------------- vertex cover
def _random_graphs(seed, count, n_max, k):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        n = int(rng.integers(2, n_max + 1))
        m = int(rng.integers(1, k + 1))
        e = rng.integers(0, n, size=(m, 2))
        e = e[e[:, 0] != e[:, 1]]
        if len(e) == 0:
            continue
        yield n, np.sort(e, axis=1)


def _run_cover(edges, n, k, limit):
    buf = np.zeros((k, 2), np.int32)
    buf[: len(edges)] = edges
    valid = np.arange(k) < len(edges)
    cover, exact = min_vertex_cover_jit(jnp.asarray(buf), jnp.asarray(valid), num_nodes=n, exact_limit=limit)
    return np.asarray(cover), bool(exact)


@pytest.mark.parametrize("limit", [0, 4, 10])
def test_vertex_cover_optimal_on_small_random_graphs(limit):
    n_nodes = 8  # fixed N (static) so the jit compiles once per limit; graphs use a subset
    for n, e in _random_graphs(limit, 60, n_nodes, 12):
        cover, exact = _run_cover(e, n_nodes, 16, limit)
        assert np.all(cover[e[:, 0]] | cover[e[:, 1]]), "not a cover"
        best = brute_force_cover_size(e, n_nodes)
        if exact:
            assert cover.sum() == best
        if limit >= n_nodes:
            assert exact and cover.sum() == best


def test_vertex_cover_always_a_cover_and_leaf_rule_exact_on_trees():
    rng = np.random.default_rng(3)
    for _ in range(20):  # random trees: the leaf rule alone is optimal
        n = 20
        parent = [int(rng.integers(0, i)) for i in range(1, n)]
        e = np.array([[p, i] for i, p in zip(range(1, n), parent)])
        cover, exact = _run_cover(e, n, 32, 0)
        assert exact and np.all(cover[e[:, 0]] | cover[e[:, 1]])
        assert cover.sum() == milp_cover_size(e, n)
    for n, e in _random_graphs(7, 20, 24, 40):  # dense-ish graphs: greedy fallback still covers
        cover, _ = _run_cover(e, 24, 48, 4)
        assert np.all(cover[e[:, 0]] | cover[e[:, 1]])
    assert brute_force_cover_size([(0, 1), (1, 2), (2, 0)], 3) == 2 == milp_cover_size([(0, 1), (1, 2), (2, 0)], 3)
    cover, exact = _run_cover(np.zeros((0, 2), int), 5, 4, 3)
    assert exact and cover.sum() == 0


def test_avoid_distance_matches_python_bfs():
    from collections import deque

    rng = np.random.default_rng(5)
    obst = rng.random((9, 37)) < 0.25  # width > 32: exercises the word carry of the packed BFS
    free = np.argwhere(~obst)
    b = 24
    src = free[rng.choice(len(free), b)]
    tgt = free[rng.choice(len(free), b)]
    rem = free[rng.choice(len(free), b)]
    rem[:4] = src[:4]  # removed == source
    rem[4:8] = tgt[4:8]  # removed == target
    got = np.asarray(jax.jit(spatial.avoid_distance)(jnp.asarray(obst), jnp.asarray(src, jnp.int32), jnp.asarray(tgt, jnp.int32),
                                            jnp.asarray(rem, jnp.int32), jnp.full((b,), 1e9, jnp.float32)))
    sets = rng.random((b, 9, 37)) < 0.02
    sets[:, :, 35:] |= True  # the last columns: some searches reach them, the others stop first
    offset = rng.integers(0, 6, b).astype(np.float32)
    bound = rng.integers(5, 40, b).astype(np.float32)
    got_sets = np.asarray(jax.jit(spatial.avoid_set_distance)(
        jnp.asarray(obst), jnp.asarray(src, jnp.int32), cost2go.pack_cols(jnp.asarray(sets)), jnp.asarray(rem, jnp.int32),
        jnp.asarray(bound), jnp.asarray(offset)))
    sets[np.arange(b), rem[:, 0], rem[:, 1]] = False  # the removed cell is never a target
    assert np.isfinite(got_sets).sum() >= 8 and np.isinf(got_sets[8:]).sum() >= 2  # both kinds occur
    for k in range(b):
        blocked = obst.copy()
        blocked[tuple(rem[k])] = True
        dist = {tuple(src[k]): 0} if not blocked[tuple(src[k])] else {}
        q = deque(dist)
        while q:
            r, c = q.popleft()
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                u = (r + dr, c + dc)
                if 0 <= u[0] < 9 and 0 <= u[1] < 37 and not blocked[u] and u not in dist:
                    dist[u] = dist[(r, c)] + 1
                    q.append(u)
        expect = dist.get(tuple(tgt[k]), np.inf) if not blocked[tuple(tgt[k])] else np.inf
        assert got[k] == expect, k
        # to a set of targets, from an offset, with a bound: offset + the nearest target's distance
        near = min([dist[u] for u in map(tuple, np.argwhere(sets[k])) if u in dist], default=np.inf)
        expect = offset[k] + near if offset[k] + near - 1 < bound[k] else np.inf
        assert got_sets[k] == expect, k


def _brute_points(paths, active, swaps):
    paths = np.asarray(paths)
    n, hp1, _ = paths.shape
    out = set()
    for h in range(1, hp1):
        for i in range(n):
            for j in range(i + 1, n):
                if not (active[i] and active[j]):
                    continue
                if (paths[i, h] == paths[j, h]).all():
                    out.add((i, j, h, False))
                elif swaps and (paths[i, h - 1] == paths[j, h]).all() and (paths[i, h] == paths[j, h - 1]).all():
                    out.add((i, j, h, True))
    return out


def test_congestion_points_match_brute_force():
    rng = np.random.default_rng(11)
    obst = jnp.asarray(rng.random((8, 8)) < 0.15)
    free = np.argwhere(~np.asarray(obst))
    n = 14
    cells = free[rng.choice(len(free), 2 * n, replace=False)]
    obs = make_obs(obst, cells[:n], cells[n:])
    paths = paths_jit(obs.fields, obs.obstacles, obs.positions, 10)
    active = np.ones(n, bool)
    active[3] = False
    fn = jax.jit(predict.congestion_points, static_argnums=(2, 3, 4))
    for swaps in (False, True):
        expect = _brute_points(paths, active, swaps)
        pts = fn(paths, jnp.asarray(active), 8, 256, swaps)
        v = np.asarray(pts.valid)
        rows = zip(np.asarray(pts.agents)[v], np.asarray(pts.h)[v], np.asarray(pts.swap)[v])
        got = {(int(a), int(b), int(h), bool(s)) for (a, b), h, s in rows}
        assert got == expect and int(pts.num_found) == len(expect)
        assert np.all(np.diff(np.asarray(pts.h)[v]) >= 0)
    assert len(expect) > 3


def _window_scan(paths, active, width, k, group, h_limit):
    """The window scan by loops: at each offset the agents sorted by (cell, id), inactive ones (and
    offsets past h_limit) apart; sorted positions t and t + d (1 <= d < group) on one cell pair up, in
    the order (h, t, d); the first k are kept."""
    paths = np.asarray(paths)
    n, hp1, _ = paths.shape
    pairs, found = [], 0
    for h in range(1, hp1):
        live = [i for i in range(n) if active[i] and h <= h_limit]
        order = sorted(live, key=lambda i: (paths[i, h, 0] * width + paths[i, h, 1], i))
        cell = [tuple(paths[i, h]) for i in order]
        found += sum(cell[t] == cell[u] for t in range(len(order)) for u in range(t + 1, len(order)))
        pairs += [(h, min(order[t], order[t + d]), max(order[t], order[t + d]))
                  for t in range(len(order)) for d in range(1, group) if t + d < len(order) and cell[t] == cell[t + d]]
    return pairs[:k], len(pairs), found


@pytest.mark.parametrize("group, k", [(2, 300), (4, 7), (4, 300), (16, 40), (16, 300)])
def test_the_kept_points_are_the_window_scans_first_k_in_its_order(group, k):
    """Exact buffers (agents, cells, offsets, padding) against the scan written as loops, on crowded
    paths (every goal in one corner region), with inactive agents and offsets cut by h_limit."""
    rng = np.random.default_rng(3)
    obst = np.zeros((6, 6), bool)
    free = [(r, c) for r in range(6) for c in range(6)]
    n = 20
    starts = [free[i] for i in rng.choice(len(free), n, replace=False)]
    goals = [free[i] for i in rng.choice(8, n)]  # few goal cells: many agents meet
    obs = make_obs(obst, starts, goals)
    paths = paths_jit(obs.fields, obs.obstacles, obs.positions, 9)
    active = np.ones(n, bool)
    active[[2, 11]] = False
    pts = jax.jit(predict.congestion_points, static_argnums=(2, 3, 4, 5, 7))(
        paths, jnp.asarray(active), 6, k, False, group, jnp.int32(7), 36)
    kept, formed, found = _window_scan(paths, active, 6, k, group, 7)
    assert formed > 7 and (group == 16 or found > formed)  # truncation and unformed pairs both occur
    v = np.asarray(pts.valid)
    assert int(pts.num_found) == found and int(pts.num_paired) == formed and int(v.sum()) == len(kept)
    assert v[:len(kept)].all()
    got = [(int(h), int(a), int(b)) for h, (a, b) in zip(np.asarray(pts.h)[v], np.asarray(pts.agents)[v])]
    assert got == kept
    cells = np.asarray(pts.cells)[v]
    assert all((cells[r] == np.asarray(paths)[[a, b], h]).all() for r, (h, a, b) in enumerate(kept))
    assert not np.asarray(pts.agents)[~v].any() and not np.asarray(pts.cells)[~v].any()
    assert (np.asarray(pts.h)[~v] == 1).all() and not np.asarray(pts.swap).any()


def _probe_one_by_one(obstacles, fields, positions, goals, agents, cells, valid, penalty, prev=None):
    """The probe without de-duplication or the side-step rule (``prev`` unused): every (agent,
    vertex) entry searched on its own."""
    p, g = positions[agents], goals[agents]
    j_here = fields[agents, p[:, 0], p[:, 1]]
    ok = valid & jnp.isfinite(j_here) & ~jnp.all(p == cells, axis=-1)
    bound = jnp.where(ok, j_here + penalty, 0.0)
    one = jax.jit(spatial.avoid_distance)  # one search per call, compiled once for all of them
    d = jnp.stack([one(obstacles, p[k:k + 1], g[k:k + 1], cells[k:k + 1], bound[k:k + 1])[0]
                   for k in range(agents.shape[0])])
    changed = ok & (d < j_here + penalty)
    detour = jnp.where(changed, jnp.minimum(d, j_here + penalty) - j_here, penalty)
    return changed, detour


def test_zero_penalty_reroutes_are_not_recomputed_and_keep_the_same_fields():
    """An agent whose every intervention has phi(D) = 0 (D = 0, no tie margin) changes no weight: it is
    not recomputed nor counted as re-routed, and recomputing it (the plain rule: every agent with an
    intervention) gives the same fields bit for bit."""
    n = 40
    obs = _dense_obs(1, 14, n)
    cfg = SteamConfig.paper(max_points=48, max_rerouted="auto")  # every re-route kept
    u = jax.jit(lambda o: congestion_update(cfg, make_params(cfg), o))(obs)
    sp, agent = np.asarray(u["point_spatial"]), np.asarray(u["point_agent"])
    weighted = np.asarray(u["penalties"]).reshape(n, -1).max(1) > 0
    zero_only = sorted(set(agent[sp & (np.asarray(u["point_detour"]) == 0)]) - set(np.flatnonzero(weighted)))
    assert zero_only and weighted.sum() >= 3  # both kinds occur
    rerouted = np.asarray(u["rerouted"])
    assert not rerouted[zero_only].any() and np.array_equal(rerouted, weighted)
    every = np.full(n, np.iinfo(np.int32).max, np.int32)
    for i in np.flatnonzero(sp)[::-1]:  # each agent's earliest intervention
        every[agent[i]] = i
    ref, applied, _ = spatial.corrected_fields(obs.obstacles, obs.goals, obs.fields, u["penalties"], jnp.asarray(every), n,
                                               cfg.corrected_field)
    assert np.asarray(applied)[zero_only].all()
    np.testing.assert_array_equal(np.asarray(ref), np.asarray(u["fields"]))


def test_update_keeps_the_reroutes_that_pay_in_the_prediction():
    """The update's re-route check composed by hand: ``corrected_fields`` from ``penalty_weights``
    with 6 slots, all paths predicted again from the corrected fields, a re-route kept iff
    ``conflict_cost * (points before - after) > arrival after - before``, else the static field; bit
    for bit, with re-routes kept, rejected and dropped over three conflict costs."""
    n = 40
    obs = _dense_obs(1, 14, n)
    cfg = SteamConfig(max_points=48, max_rerouted=6, horizon=16)
    k, group, m, _ = cfg.sizes(n)
    update = jax.jit(lambda o, p: congestion_update(cfg, p, o))  # conflict_cost is traced: one compile
    seen = {"kept": 0, "rejected": 0, "dropped": 0}
    for cost in (0.5, 2.0, 16.0):
        sp = make_params(cfg).replace(conflict_cost=jnp.float32(cost))
        u = update(obs, sp)
        pt, agent, det = (np.asarray(u[x]) for x in ("point_spatial", "point_agent", "point_detour"))
        vals = np.asarray(spatial.phi(jnp.asarray(det), sp.phi_scale, cfg.phi) + sp.tie_margin)
        priority = np.full(n, np.iinfo(np.int32).max, np.int32)
        for i in np.flatnonzero(pt & (vals > 0))[::-1]:  # each agent's earliest weighing point
            priority[agent[i]] = i
        fields, applied, dropped = spatial.corrected_fields(obs.obstacles, obs.goals, obs.fields, u["penalties"],
                                                            jnp.asarray(priority), min(n, k, m), cfg.corrected_field)
        in_points = obs.active & ~u["parked"]

        def points(paths):
            return predict.congestion_points(paths, in_points, 14, k, cfg.detect_swaps, group, None, 14 * 14, None)

        def per_agent(pts):
            rows = np.where(np.asarray(pts.valid)[:, None], np.asarray(pts.agents), n).reshape(-1)
            return np.bincount(rows, minlength=n + 1)[:n]

        paths = u["paths"]
        again = paths_jit(fields, obs.obstacles, obs.positions, 16)
        longer = np.asarray(predict.arrival_offsets(again, obs.goals) - predict.arrival_offsets(paths, obs.goals))
        saved = per_agent(u["points"]) - per_agent(points(again))
        keep = np.asarray(applied) & (cost * saved > longer)
        np.testing.assert_array_equal(np.asarray(u["rerouted"]), keep)
        np.testing.assert_array_equal(np.asarray(u["rejected"]), np.asarray(applied) & ~keep)
        np.testing.assert_array_equal(np.asarray(u["fields"]), np.where(keep[:, None, None], fields, obs.fields))
        assert int(u["rerouted_dropped"]) == int(dropped)
        seen["kept"] += keep.sum()
        seen["rejected"] += (np.asarray(applied) & ~keep).sum()
        seen["dropped"] += int(dropped)
    assert seen["kept"] and seen["rejected"] and seen["dropped"]


def _dense_obs(seed, size, n, steps=128):
    from steam_jax import env, maps, runner, tasks

    task = tasks.sample_task(jax.random.PRNGKey(seed), maps.random_map(seed, size, size, 0.3), n)
    st = env.reset(env.EnvConfig(max_episode_steps=steps), task)
    return runner.observation(st, cost2go.distance_fields(st.obstacles, st.goals), jnp.zeros((n,), jnp.int32))


def test_probe_searches_each_pair_once_with_the_same_results():
    obs = _dense_obs(3, 12, 24)
    rng = np.random.default_rng(0)
    agents = jnp.asarray(rng.integers(0, 24, 40), jnp.int32)
    paths = paths_jit(obs.fields, obs.obstacles, obs.positions, 12)
    steps = rng.integers(1, 8, 40)
    cells = paths[agents, jnp.asarray(steps)]  # vertices on the agents' own paths
    agents, cells = jnp.concatenate([agents, agents[:10]]), jnp.concatenate([cells, cells[:10]])  # duplicates
    valid = jnp.asarray(rng.random(50) < 0.85)
    args = (obs.obstacles, obs.fields, obs.positions, obs.goals, agents, cells, valid, jnp.float32(1e4))
    got = probe_jit(*args)
    ref = _probe_one_by_one(*args)
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for lam in (2.0, 3.5):  # a bound that stops searches, counted from J(v) in the level-set search
        small = args[:-1] + (jnp.float32(lam),)
        for a, b in zip(probe_jit(*small), _probe_one_by_one(*small)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.asarray(got[0]).any() and (np.asarray(got[1])[np.asarray(got[0])] > 0).any()
    # with each vertex's predecessor on the path: equal-length side steps are found without a search
    prev = paths[agents, jnp.asarray(np.concatenate([steps, steps[:10]])) - 1]
    side = jax.jit(spatial.probe)(*args, prev)
    for a, b in zip(side, ref):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    nbr = np.asarray(cost2go.next_cells(obs.obstacles, prev))[:, 1:]
    f = np.asarray(obs.fields)[np.asarray(agents)]
    j_prev = f[np.arange(50), np.asarray(prev)[:, 0], np.asarray(prev)[:, 1]]
    two_ways = (f[np.arange(50)[:, None], nbr[..., 0], nbr[..., 1]] == (j_prev - 1)[:, None]).sum(1) >= 2
    assert (two_ways & np.asarray(valid)).sum() >= 5  # the rule is exercised, and its results match
    assert (np.asarray(side[1])[two_ways & np.asarray(valid)] == 0).all()


def test_update_equals_the_plain_algorithms(monkeypatch):
    """The whole congestion-aware update with the fast exact algorithms (warm-started staged fields,
    successor-table prediction, packed sorts, de-duplicated staged probes) equals the plain ones."""
    from steam_jax import ops
    from steam_jax.steam import wrapper

    obs = jax.tree.map(lambda *x: jnp.stack(x), *[_dense_obs(s, 14, 40) for s in (1, 2)])
    cfg = SteamConfig(max_points=48, max_rerouted=24)
    fn = jax.vmap(lambda o: congestion_update(cfg, make_params(cfg), o))
    fast = jax.jit(fn)(obs)
    assert int(fast["points"].num_found.min()) > 10 and int(fast["rerouted"].sum()) > 4

    plain_fields = cost2go.weighted_distance_fields_reference
    monkeypatch.setattr(cost2go, "weighted_distance_fields", lambda o, g, w, active=None: plain_fields(o, g, w))
    monkeypatch.setattr(wrapper, "predict_paths", lambda f, o, p, h: cost2go.shortest_path_rollout(f, o, p, h, jnp.ones_like(f)))
    monkeypatch.setattr(predict, "stable_argsort", lambda k, bound: jnp.argsort(k, axis=-1, stable=True))
    monkeypatch.setattr(predict, "first_true", lambda m, size: jnp.nonzero(m, size=size, fill_value=0)[0])
    monkeypatch.setattr(spatial, "probe", _probe_one_by_one)
    plain = jax.jit(fn)(obs)
    assert ops.first_true is not predict.first_true  # the plain forms were traced
    for (path, a), (_, b) in zip(jax.tree_util.tree_leaves_with_path(fast), jax.tree_util.tree_leaves_with_path(plain)):
        assert np.array_equal(np.asarray(a), np.asarray(b)), jax.tree_util.keystr(path)
