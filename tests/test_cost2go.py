"""cost2go against plain-Python BFS / Dijkstra on random maps, mazes and maps with unreachable regions."""

from __future__ import annotations

from collections import deque

import jax
import jax.numpy as jnp
from jax import lax
import numpy as np
import pytest

from grid_reference import dijkstra_field

from steam_jax import cost2go, ops
from steam_jax.types import MOVES_NP


def py_bfs(obst, goal):
    h, w = obst.shape
    d = np.full((h, w), np.inf)
    if obst[goal]:
        return d
    d[goal] = 0
    q = deque([goal])
    while q:
        r, c = q.popleft()
        for dr, dc in MOVES_NP[1:]:
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and not obst[rr, cc] and d[rr, cc] == np.inf:
                d[rr, cc] = d[r, c] + 1
                q.append((rr, cc))
    return d


def _maze(rng, h, w):
    """Backtracker maze on odd cells plus a few knocked-out walls (long BFS depth, loops)."""
    obst = np.ones((h, w), bool)
    stack = [(0, 0)]
    obst[0, 0] = False
    seen = {(0, 0)}
    while stack:
        r, c = stack[-1]
        nb = [(r + dr, c + dc) for dr, dc in ((-2, 0), (2, 0), (0, -2), (0, 2))
              if 0 <= r + dr < h and 0 <= c + dc < w and (r + dr, c + dc) not in seen]
        if not nb:
            stack.pop()
            continue
        nr, nc = nb[rng.integers(len(nb))]
        obst[(r + nr) // 2, (c + nc) // 2] = False
        obst[nr, nc] = False
        seen.add((nr, nc))
        stack.append((nr, nc))
    walls = np.argwhere(obst)
    for r, c in walls[rng.choice(len(walls), size=len(walls) // 10, replace=False)]:
        obst[r, c] = False
    return obst


def _scenes():
    rng = np.random.default_rng(0)
    out = []
    for k in range(6):
        h, w = rng.integers(5, 24, size=2)
        out.append(("random", rng.random((h, w)) < rng.uniform(0.0, 0.45)))
    for k in range(3):
        out.append(("maze", _maze(rng, 15 + 2 * k, 17)))
    # two rooms separated by a wall: unreachable region
    o = np.zeros((9, 13), bool)
    o[:, 6] = True
    out.append(("split", o))
    return out


SCENES = _scenes()


@pytest.mark.parametrize("kind,obst", SCENES, ids=[f"{k}{i}" for i, (k, _) in enumerate(SCENES)])
def test_distance_fields_match_python_bfs(kind, obst):
    rng = np.random.default_rng(obst.size)
    cells = np.argwhere(np.ones_like(obst))  # include obstacle goals: all-inf field
    goals = cells[rng.choice(len(cells), size=min(6, len(cells)), replace=False)]
    got = np.asarray(cost2go.distance_fields_jit(jnp.asarray(obst), jnp.asarray(goals, jnp.int32)))
    assert got.dtype == np.float32 and got.shape == (len(goals),) + obst.shape
    for i, g in enumerate(goals):
        np.testing.assert_array_equal(got[i], py_bfs(obst, tuple(g)))


# Widths around the 32-column words of the packed wavefront (a word edge inside walls, corridors
# along one row or column, a map exactly one word wide, several words).
WIDE = [(1, 1), (1, 40), (40, 1), (3, 31), (5, 32), (4, 33), (6, 64), (7, 65), (9, 70)]


@pytest.mark.parametrize("hw", WIDE, ids=lambda hw: f"{hw[0]}x{hw[1]}")
def test_bfs_matches_python_bfs_across_word_edges(hw):
    h, w = hw
    rng = np.random.default_rng(h * 100 + w)
    obst = rng.random((h, w)) < 0.25
    if w > 33:  # a wall on the word edge with one gap, so paths must cross words there
        obst[:, 31:33] = True
        obst[h // 2, 31:33] = False
    cells = np.argwhere(np.ones_like(obst))
    goals = cells[rng.choice(len(cells), size=min(5, len(cells)), replace=False)]
    got = np.asarray(cost2go.distance_fields_jit(jnp.asarray(obst), jnp.asarray(goals, jnp.int32)))
    for i, g in enumerate(goals):
        np.testing.assert_array_equal(got[i], py_bfs(obst, tuple(g)))
    for depth in (0, 1, 5):  # the bounded wavefront: exactly the cells within `depth`, inf beyond
        cut = np.asarray(cost2go.bfs_fields(jnp.asarray(obst), jnp.asarray(goals, jnp.int32), depth))
        for i, g in enumerate(goals):
            ref = py_bfs(obst, tuple(g))
            np.testing.assert_array_equal(cut[i], np.where(ref <= depth, ref, np.inf))


def test_bfs_depth_uses_every_distance_bit():
    """A snake corridor whose far end is H*W - 1 = 62 moves away: every bit plane of the stored
    distance is exercised (62 = 0b111110), then an 84-cell corridor (83 = 0b1010011, 7 planes)."""
    obst = np.zeros((7, 9), bool)
    got = np.asarray(cost2go.distance_fields(jnp.asarray(obst), jnp.asarray([[0, 0]])))[0]
    np.testing.assert_array_equal(got, py_bfs(obst, (0, 0)))
    snake = np.ones((9, 16), bool)
    snake[0::2, :] = False
    snake[1::4, 15] = False
    snake[3::4, 0] = False
    got = np.asarray(cost2go.distance_fields(jnp.asarray(snake), jnp.asarray([[0, 0]])))[0]
    ref = py_bfs(snake, (0, 0))
    assert ref[np.isfinite(ref)].max() == 5 * 16 + 4 - 1 == 83  # one corridor of 84 cells
    np.testing.assert_array_equal(got, ref)
    # the staged wavefront (``active``): sources along the corridor finish at many depths (at a
    # depth cut too), in different stages, and keep every distance bit
    corridor = np.argwhere(np.isfinite(ref))
    src = corridor[np.argsort(ref[np.isfinite(ref)])][[0, 7, 8, 15, 16, 40, 41, 42, 60, 83]]
    act = np.array([True] * 9 + [False])
    for depth in (None, 23, 40):
        plain = np.asarray(cost2go.bfs_fields(jnp.asarray(snake), jnp.asarray(src), depth))
        staged = np.asarray(cost2go.bfs_fields(jnp.asarray(snake), jnp.asarray(src), depth, jnp.asarray(act)))
        np.testing.assert_array_equal(staged[act], plain[act], err_msg=f"depth {depth}")
        assert np.isinf(staged[~act]).all()
        if depth is None:
            np.testing.assert_array_equal(staged[0], ref)


@pytest.mark.parametrize("kind,obst", SCENES[:4] + SCENES[6:], ids=lambda x: x if isinstance(x, str) else "")
def test_weighted_fields_match_dijkstra(kind, obst):
    rng = np.random.default_rng(obst.size + 1)
    free = np.argwhere(~obst)
    goals = free[rng.choice(len(free), size=min(4, len(free)), replace=False)]
    wts = rng.integers(1, 6, size=(len(goals),) + obst.shape).astype(np.float32)
    wts += rng.random(wts.shape).astype(np.float32) * (rng.random(wts.shape) < 0.1) * 30
    got = np.asarray(cost2go.weighted_distance_fields_jit(jnp.asarray(obst), jnp.asarray(goals), jnp.asarray(wts)))
    for i, g in enumerate(goals):
        np.testing.assert_allclose(got[i], dijkstra_field(obst, tuple(g), wts[i]), rtol=1e-6)


def test_unit_weights_reproduce_bfs_exactly():
    obst = SCENES[7][1]
    free = np.argwhere(~obst)
    goals = jnp.asarray(free[:5])
    a = cost2go.distance_fields_jit(jnp.asarray(obst), goals)
    b = cost2go.weighted_distance_fields_jit(jnp.asarray(obst), goals, jnp.ones((5,) + obst.shape))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_unreachable_sentinel_is_inf():
    o = np.zeros((5, 7), bool)
    o[:, 3] = True
    d = np.asarray(cost2go.distance_fields(jnp.asarray(o), jnp.asarray([[2, 1]])))[0]
    assert cost2go.UNREACHABLE == np.inf
    assert np.all(np.isinf(d[:, 3:]))  # wall and the far room
    assert d[2, 1] == 0 and d[0, 0] == 3


def test_rollout_follows_shortest_path_with_documented_tiebreak():
    # open 4x4 grid, agent at (0,0), goal (2,2): up/down/left/right order prefers "down" first.
    o = np.zeros((4, 4), bool)
    f = cost2go.distance_fields(jnp.asarray(o), jnp.asarray([[2, 2]]))
    path = np.asarray(cost2go.shortest_path_rollout(f, jnp.asarray(o), jnp.asarray([[0, 0]]), 6))[0]
    expected = [(0, 0), (1, 0), (2, 0), (2, 1), (2, 2), (2, 2), (2, 2)]
    assert [tuple(p) for p in path] == expected


def test_rollout_paths_are_shortest_on_random_maps():
    obst = SCENES[2][1]
    rng = np.random.default_rng(3)
    free = np.argwhere(~obst)
    idx = rng.choice(len(free), size=12, replace=False)
    starts, goals = free[idx[:6]], free[idx[6:]]
    f = cost2go.distance_fields(jnp.asarray(obst), jnp.asarray(goals))
    horizon = 40
    paths = np.asarray(cost2go.shortest_path_rollout(f, jnp.asarray(obst), jnp.asarray(starts), horizon))
    fn = np.asarray(f)
    for i in range(6):
        d0 = fn[i][tuple(starts[i])]
        for t in range(horizon):
            a, b = paths[i, t], paths[i, t + 1]
            assert not obst[tuple(b)]
            assert np.abs(a - b).sum() <= 1
            if np.isfinite(d0) and t < d0:
                assert fn[i][tuple(b)] == fn[i][tuple(a)] - 1  # strictly downhill until the goal
            elif np.isfinite(d0):
                assert tuple(b) == tuple(goals[i])  # then stays on the goal


def test_weighted_rollout_avoids_penalised_cell():
    # corridor around a pillar: two equal routes; penalising the first route's cell makes it take the other
    o = np.zeros((3, 3), bool)
    o[1, 1] = True
    goal = jnp.asarray([[2, 2]])
    w = jnp.ones((1, 3, 3))
    f = cost2go.weighted_distance_fields(jnp.asarray(o), goal, w)
    p = np.asarray(cost2go.shortest_path_rollout(f, jnp.asarray(o), jnp.asarray([[0, 0]]), 4, weights=w))[0]
    assert tuple(p[1]) == (1, 0)  # "down" wins the tie
    w2 = w.at[0, 1, 0].add(10.0)
    f2 = cost2go.weighted_distance_fields(jnp.asarray(o), goal, w2)
    p2 = np.asarray(cost2go.shortest_path_rollout(f2, jnp.asarray(o), jnp.asarray([[0, 0]]), 4, weights=w2))[0]
    assert [tuple(x) for x in p2] == [(0, 0), (0, 1), (0, 2), (1, 2), (2, 2)]


def test_fields_vmap_over_episodes_equals_loop():
    obs = np.stack([SCENES[0][1][:5, :5], SCENES[1][1][:5, :5]])
    goals = np.array([[[0, 0], [4, 4]], [[1, 1], [3, 2]]])
    batched = jax.vmap(cost2go.distance_fields)(jnp.asarray(obs), jnp.asarray(goals))
    for b in range(2):
        single = cost2go.distance_fields(jnp.asarray(obs[b]), jnp.asarray(goals[b]))
        np.testing.assert_array_equal(np.asarray(batched[b]), np.asarray(single))


def _penalty_scene(obst, rng, n, integer):
    """Goals and sparse penalties like STEAM's: a few cells of weight 1 + D**2 per field (some on goals)."""
    free = np.argwhere(~obst)
    goals = free[rng.choice(len(free), size=n, replace=False)]
    w = np.ones((n,) + obst.shape, np.float32)
    for i in range(n):
        cells = free[rng.choice(len(free), size=int(rng.integers(0, 6)), replace=False)]
        d = rng.integers(0, 7, size=len(cells)).astype(np.float32)
        w[i, cells[:, 0], cells[:, 1]] += d * d if integer else 0.37 * d * d + 0.013
    w[0, goals[0][0], goals[0][1]] = 5.0  # a penalised goal: the warm start is empty for this field
    return goals, w


@pytest.mark.parametrize("integer", [True, False])
@pytest.mark.parametrize("kind", ["random", "maze"])
def test_weighted_fields_bit_identical_to_plain_jacobi(kind, integer):
    from steam_jax import maps

    text = maps.random_map(4, 24, 40, 0.3) if kind == "random" else maps.maze_map(2, 25, 41)
    obst = maps.parse_map(text).obstacles
    rng = np.random.default_rng(7 + integer)
    goals, w = _penalty_scene(obst, rng, 12, integer)
    args = (jnp.asarray(obst), jnp.asarray(goals, jnp.int32), jnp.asarray(w))
    got = np.asarray(jax.jit(cost2go.weighted_distance_fields)(*args))
    ref = np.asarray(jax.jit(cost2go.weighted_distance_fields_reference)(*args))
    assert np.array_equal(got, ref)  # bit for bit, inf included
    assert np.isfinite(got).any() and (got > np.asarray(cost2go.distance_fields(*args[:2]))).any()
    active = jnp.asarray(np.arange(12) % 3 != 0)
    part = np.asarray(jax.jit(cost2go.weighted_distance_fields)(*args, active))
    assert np.array_equal(part[np.asarray(active)], ref[np.asarray(active)])
    assert np.all(np.isinf(part[~np.asarray(active)]))


def test_staged_while_equals_plain_loop():
    # item i counts up to its own limit; shared counter = number of iterations of the plain loop
    limits = jnp.asarray([0, 3, 17, 1, 9, 9, 40, 2, 5, 0, 33], jnp.int32)

    def step(items, alive, k):
        x, lim = items
        x = jnp.where(alive, x + 1, x)
        return (x, lim), x < lim, k + 1

    for shrink in (2, 4, 100):
        (x, _), alive, k = cost2go.staged_while(step, (jnp.zeros_like(limits), limits), limits > 0, jnp.int32(0), shrink)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(limits))
        assert not np.asarray(alive).any() and int(k) == 40


def test_staged_while_pools_the_episodes_of_a_vmap():
    # under vmap (one or two levels, and inside a batched while loop) every episode's items see the
    # iterations of their own plain loop; the pooled loop runs as long as the slowest item
    limits = jnp.asarray(np.random.default_rng(3).integers(0, 30, size=(2, 3, 11)), jnp.int32)

    def step(items, alive, k):
        x, lim = items
        x = jnp.where(alive, x + 1, x)
        return (x, lim), x < lim, k + 1

    def count(lim):
        (x, _), alive, k = cost2go.staged_while(step, (jnp.zeros_like(lim), lim), lim > 0, jnp.int32(0))
        return x, alive, k

    x, alive, k = jax.jit(jax.vmap(count))(limits[0])
    np.testing.assert_array_equal(np.asarray(x), np.asarray(limits[0]))
    assert not np.asarray(alive).any() and np.all(np.asarray(k) == int(limits[0].max()))
    x, _, _ = jax.jit(jax.vmap(jax.vmap(count)))(limits)
    np.testing.assert_array_equal(np.asarray(x), np.asarray(limits))

    def guarded(lim, go):  # the pattern of ops.at_most_once: a batched predicate around the loop
        return lax.while_loop(lambda c: c[1], lambda c: (count(lim)[0], False), (jnp.zeros_like(lim), go))[0]

    x = jax.jit(jax.vmap(guarded))(limits[0], jnp.asarray([True, False, True]))
    np.testing.assert_array_equal(np.asarray(x), np.asarray(limits[0]) * np.asarray([1, 0, 1])[:, None])


def test_level_sets_from_distance_planes():
    # every level of real BFS fields (unreachable cells included, W > 32 for the word carry) equals
    # the packed comparison of the float field; pad columns are masked by the free cells
    rng = np.random.default_rng(8)
    obst = jnp.asarray(rng.random((7, 37)) < 0.3)
    free = np.argwhere(~np.asarray(obst))
    goals = jnp.asarray(free[rng.choice(len(free), 5)], jnp.int32)
    f = cost2go.distance_fields(obst, goals)
    planes = cost2go.distance_planes(f)
    assert planes.shape == (5, (7 * 37).bit_length(), 7, 2)
    rows = jnp.asarray(np.repeat(np.arange(5), 12), jnp.int32)
    levels = jnp.asarray(np.tile(np.arange(12), 5), jnp.float32)
    got = cost2go.level_sets(planes, rows, levels) & cost2go.pack_cols(~obst)[None]
    np.testing.assert_array_equal(np.asarray(got), np.asarray(cost2go.pack_cols(f[rows] == levels[:, None, None])))
    assert np.isinf(np.asarray(f)).any() and np.asarray(got).any()


def test_live_map_computes_the_live_items_only():
    # fn sees blocks of live items (plus padding marked dead), each with its episode's shared array
    # and its own table row; every live item's results replace its dest row of out, every other row
    # keeps out: unbatched, pooled under one or two vmaps (shared batched or not), and with none alive
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.normal(size=(2, 3, 7, 2)), jnp.float32)  # tables: 7 rows per episode
    scale = jnp.asarray(rng.normal(size=(2, 3)), jnp.float32)  # shared: one per episode
    rows = jnp.asarray(rng.integers(0, 7, size=(2, 3, 10)), jnp.int32)
    dest = jnp.asarray(np.stack([[rng.permutation(12)[:10] for _ in range(3)] for _ in range(2)]), jnp.int32)
    alive = jnp.asarray(rng.random((2, 3, 10)) < 0.4).at[0, 1].set(False)
    out0 = {"sq": jnp.full((2, 3, 12, 2), 5.0), "n": jnp.full((2, 3, 12), 7.0)}
    seen = []

    def fn(sh, tb, live):
        (s,), (v,) = sh, tb
        seen.append(v.shape[0])
        return {"sq": jnp.where(live[:, None], s[:, None] * v * v, -1.0), "n": jnp.sum(v, axis=1)}

    def want(x, scale, rows, dest, alive, out):  # one episode, by loops
        out = jax.tree.map(np.array, out)
        for i in np.nonzero(np.asarray(alive))[0]:
            v = np.asarray(x)[rows[i]]
            out["sq"][dest[i]] = np.asarray(scale) * v * v
            out["n"][dest[i]] = v.sum()
        return out

    for blocks in (1, 3, 8):
        def one(x, scale, rows, alive, out, dest, blocks=blocks):
            return cost2go.live_map(fn, (scale,), (x,), rows, alive, out, dest, blocks)
        e0 = lambda a: jax.tree.map(lambda t: t[0, 0], a)  # noqa: E731
        ax = (0, None, 0, 0, 0, 0)  # one map shared by every episode
        cases = [(one, (x[0, 0], scale[0, 0], rows[0, 0], alive[0, 0], e0(out0), dest[0, 0]), [(0, 0)]),
                 (jax.vmap(one), (x[0], scale[0], rows[0], alive[0], jax.tree.map(lambda t: t[0], out0), dest[0]),
                  [(0, j) for j in range(3)]),
                 (jax.vmap(jax.vmap(one)), (x, scale, rows, alive, out0, dest), [(i, j) for i in range(2) for j in range(3)]),
                 (jax.vmap(jax.vmap(one, in_axes=ax), in_axes=ax), (x, scale[0, 0], rows, alive, out0, dest),
                  [(i, j) for i in range(2) for j in range(3)])]
        for k, (f, args, eps) in enumerate(cases):
            got = jax.jit(f)(*args)
            for i, j in eps:
                s = scale[0, 0] if k == 3 else scale[i, j]
                ref = want(x[i, j], s, np.asarray(rows[i, j]), np.asarray(dest[i, j]), alive[i, j],
                           jax.tree.map(lambda t: t[i, j], out0))
                g = got if k == 0 else jax.tree.map(lambda t: t[j] if k == 1 else t[i, j], got)
                for name in ref:
                    np.testing.assert_allclose(np.asarray(g[name]), ref[name], rtol=0, atol=0)
    assert 60 // 8 + 1 in seen  # pooled: a block of the whole batch's items
    none = jax.jit(lambda *a: cost2go.live_map(fn, (a[1],), (a[0],), a[2], a[3], a[4], a[5], 4))(
        x[0, 1], scale[0, 1], rows[0, 1], alive[0, 1], jax.tree.map(lambda t: t[0, 1], out0), dest[0, 1])
    assert np.all(np.asarray(none["sq"]) == 5.0) and np.all(np.asarray(none["n"]) == 7.0)


def test_batched_fields_and_probes_equal_one_episode_at_a_time():
    from steam_jax import maps
    from steam_jax.steam import spatial

    rng = np.random.default_rng(5)
    obst = np.stack([maps.parse_map(maps.random_map(s, 20, 23, 0.3)).obstacles for s in range(3)])
    scenes = [_penalty_scene(o, rng, 6, s != 1) for s, o in enumerate(obst)]
    goals = jnp.asarray(np.stack([g for g, _ in scenes]), jnp.int32)
    w = jnp.asarray(np.stack([w for _, w in scenes]))
    active = jnp.asarray(rng.random((3, 6)) < 0.7)
    o = jnp.asarray(obst)
    free_cells = [np.argwhere(~x) for x in obst]
    pick = lambda k: np.stack([f[rng.choice(len(f), size=8)] for f in free_cells])  # noqa: E731
    src, tgt, rem = (jnp.asarray(pick(k), jnp.int32) for k in range(3))
    bound = jnp.asarray(rng.choice([3.0, 40.0, np.inf], size=(3, 8)), jnp.float32)
    fns = {
        "weighted": lambda i: cost2go.weighted_distance_fields(o[i], goals[i], w[i], active[i]),
        "bfs": lambda i: cost2go.bfs_fields(o[i], goals[i], active=active[i]),
        "probes": lambda i: spatial.avoid_distance(o[i], src[i], tgt[i], rem[i], bound[i]),
    }
    def guarded(i):  # as STEAM's update runs them: inside a batched at-most-once loop
        zeros = jax.eval_shape(lambda: {k: f(0) for k, f in fns.items()})
        zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), zeros)
        return ops.at_most_once(i >= 0, lambda _, j: {k: f(j) for k, f in fns.items()}, zeros, i)

    batched = jax.jit(jax.vmap(guarded))(jnp.arange(3))
    for i in range(3):
        for k, f in fns.items():
            assert np.array_equal(np.asarray(batched[k][i]), np.asarray(jax.jit(f)(i))), (k, i)
    assert np.isfinite(np.asarray(batched["probes"])).any() and np.isinf(np.asarray(batched["probes"])).any()


def test_masked_bfs_fields_match_python_bfs():
    rng = np.random.default_rng(11)
    obst = rng.random((7, 35)) < 0.2
    free = np.argwhere(~obst)
    src = free[rng.choice(len(free), 5, replace=False)]
    masks = np.stack([~obst & (rng.random(obst.shape) > 0.1) for _ in range(5)])
    masks[0, src[0][0], src[0][1]] = False  # a source outside its mask: all inf
    got = np.asarray(cost2go.masked_bfs_fields(jnp.asarray(masks), jnp.asarray(src, jnp.int32)))
    for i in range(5):
        np.testing.assert_array_equal(got[i], py_bfs(~masks[i], tuple(src[i])))


def test_successor_table_rollout_equals_action_loop():
    obst = SCENES[2][1].copy()
    rng = np.random.default_rng(13)
    free = np.argwhere(~obst)
    idx = rng.choice(len(free), size=16, replace=False)
    starts, goals = free[idx[:8]], free[idx[8:]]
    goals[0] = starts[0]  # on its goal: waits
    obst[tuple(goals[1])] = True  # an unreachable goal: all-inf field, waits
    f = cost2go.distance_fields(jnp.asarray(obst), jnp.asarray(goals))
    got = np.asarray(cost2go.shortest_path_rollout(f, jnp.asarray(obst), jnp.asarray(starts), 30))
    pos, ref = jnp.asarray(starts), [np.asarray(starts)]
    for _ in range(30):
        pos = pos + jnp.asarray(MOVES_NP)[cost2go.greedy_actions(f, jnp.asarray(obst), pos)]
        ref.append(np.asarray(pos))
    np.testing.assert_array_equal(got, np.stack(ref, 1))
    assert (got[0] == starts[0]).all() and (got[1] == starts[1]).all()
    # the move table at every free cell is greedy_actions' choice there, and a rollout handed the
    # table walks the same paths
    moves = cost2go.greedy_moves(f, jnp.asarray(obst))
    assert moves.dtype == jnp.uint8
    cells = jnp.asarray(free)
    for a in range(8):
        acts = cost2go.greedy_actions(f[a:a + 1].repeat(len(free), 0), jnp.asarray(obst), cells)
        np.testing.assert_array_equal(np.asarray(moves[a])[free[:, 0] * obst.shape[1] + free[:, 1]], np.asarray(acts))
    np.testing.assert_array_equal(
        np.asarray(cost2go.shortest_path_rollout(f, jnp.asarray(obst), jnp.asarray(starts), 30, moves=moves)), got)
    with pytest.raises(ValueError, match="unit-weight move table"):
        cost2go.shortest_path_rollout(f, jnp.asarray(obst), jnp.asarray(starts), 3, weights=jnp.ones_like(f), moves=moves)


def test_successor_table_never_enters_a_wall_with_a_finite_value():
    # fields that are finite on obstacles (e.g. padded or hand-made) must still not be entered
    o = np.zeros((3, 4), bool)
    o[1, 1] = True
    f = np.array(cost2go.distance_fields(jnp.asarray(o), jnp.asarray([[2, 1]])))
    f[0, 1, 1] = -5.0  # a finite (and attractive) value on the wall
    got = np.asarray(cost2go.shortest_path_rollout(jnp.asarray(f), jnp.asarray(o), jnp.asarray([[0, 1]]), 3))[0]
    pos, ref = jnp.asarray([[0, 1]]), [(0, 1)]
    for _ in range(3):
        pos = pos + jnp.asarray(MOVES_NP)[cost2go.greedy_actions(jnp.asarray(f), jnp.asarray(o), pos)]
        ref.append(tuple(np.asarray(pos)[0]))
    assert [tuple(x) for x in got] == ref and (1, 1) not in ref


def test_searching_only_active_sources_keeps_their_fields():
    """``active`` (the staged BFS): the active sources' fields are the plain ones bit for bit, with and
    without a depth cut and within per-source masks; inactive ones come back all +inf."""
    for seed, (h, w) in enumerate([(12, 12), (9, 37), (20, 70)]):
        rng = np.random.default_rng(seed)
        obst = jnp.asarray(rng.random((h, w)) < 0.3)
        free = np.argwhere(~np.asarray(obst))
        src = jnp.asarray(free[rng.choice(len(free), 10)], jnp.int32)
        act = rng.random(10) < 0.6
        for depth in (None, 3, 17):
            plain = np.asarray(cost2go.bfs_fields(obst, src, depth))
            got = np.asarray(jax.jit(cost2go.bfs_fields, static_argnums=2)(obst, src, depth, jnp.asarray(act)))
            np.testing.assert_array_equal(got[act], plain[act])
            assert np.isinf(got[~act]).all()
        masks = jnp.asarray(rng.random((10, h, w)) < 0.8) & ~obst[None]
        plain = np.asarray(cost2go.masked_bfs_fields(masks, src))
        got = np.asarray(jax.jit(cost2go.masked_bfs_fields)(masks, src, jnp.asarray(act)))
        np.testing.assert_array_equal(got[act], plain[act])
        assert np.isinf(got[~act]).all() and np.isfinite(got[act]).sum() > 20
