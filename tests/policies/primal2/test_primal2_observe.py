"""PRIMAL2 observation: exact against the official observer's outputs, plus hand-computed scenes.

Reference data: ../shared/primal2-reference/observations (40 scenes, 592 official observations).
To keep compilation to a handful of programs, scenes are padded (bottom/right obstacles, extra
*inactive* agents) to a few fixed shapes; padding changes no coordinate and no value (tested by the
reference scenes themselves, which are all observed padded, and by the unpadded ``observe`` calls).
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from steam_jax import cost2go
from steam_jax.policies.primal2.corridors import (
    corridor_tables,
    corridor_tables_reference,
)
from steam_jax.policies.primal2.observe import (
    history_init,
    history_last,
    history_update,
    observe,
    observe_from_tables,
)
from tests.conftest import SHARED

REF = SHARED / "primal2-reference" / "observations"


def _kernel(obst, pos, goals, last, still, fields, nfields, active):
    return observe_from_tables(corridor_tables(obst), obst, pos, goals, last, still, fields, nfields, active)


# Few compiled programs: one batched (the 40 scenes), one single at the hand-scene shape.
_batched = jax.jit(jax.vmap(_kernel))
_single = jax.jit(_kernel)
_fields_batched = jax.jit(jax.vmap(cost2go.distance_fields))
_tables_batched = jax.jit(jax.vmap(corridor_tables))
_tables_single = jax.jit(corridor_tables)
TW = 16  # hand maps are padded to TW x TW; flat indices below use this width


def _tables(m):
    """Corridor tables of a hand map padded (bottom/right obstacles) to TW x TW, cropped back."""
    h, w = m.shape
    t = _tables_single(np.pad(m, ((0, TW - h), (0, TW - w)), constant_values=True))
    return type(t)(*(np.asarray(x)[:h, :w] for x in t))


def _pad_scene(obst, pos, goals, ngoals, last, still, shape, n):
    """Pad to ``shape`` (obstacles bottom/right) and ``n`` agents (inactive dummies on cell 0, 0)."""
    h, w = obst.shape
    o = np.ones(shape, bool)
    o[:h, :w] = obst
    k = len(pos)

    def cells(a):
        out = np.zeros((n, 2), np.int32)
        out[:k] = a
        return out

    st = np.ones(n, bool)
    st[:k] = still
    act = np.zeros(n, bool)
    act[:k] = True
    return o, cells(pos), cells(goals), cells(ngoals), cells(last), st, act


def _obs(obst, pos, goals, ngoals=None, last=None, still=None, fields=None, shape=(16, 16), n=6, active=None):
    """Observe a small hand-made scene through the jitted kernel (one fixed padded shape)."""
    obst = np.asarray(obst, bool)
    pos = np.asarray(pos, np.int32)
    goals = np.asarray(goals, np.int32)
    ngoals = goals if ngoals is None else np.asarray(ngoals, np.int32)
    last = pos if last is None else np.asarray(last, np.int32)
    still = np.all(last == pos, axis=1) if still is None else np.asarray(still, bool)
    o, p, g, ng, la, st, act = _pad_scene(obst, pos, goals, ngoals, last, still, shape, n)
    if active is not None:
        act[: len(pos)] = active
    f, nf = cost2go.distance_fields_jit(o, g), cost2go.distance_fields_jit(o, ng)
    if fields is not None:  # given fields for the real agents (the padding adds obstacle cells)
        f = np.asarray(f).copy()
        f[: len(pos), : obst.shape[0], : obst.shape[1]] = fields
        nf = f
    maps, vec = _single(o, p, g, la, st, f, nf, act)
    return np.asarray(maps)[: len(pos)], np.asarray(vec)[: len(pos)]


def grid(rows):
    return np.array([[ch == "#" for ch in r] for r in rows])


def _two_room_map():
    """Two 4x7 rooms (cols 1-4 and 10-13, rows 1-7) joined by a corridor along row 4."""
    m = np.ones((9, 15), bool)
    m[1:8, 1:5] = False
    m[1:8, 10:14] = False
    m[4, 5:10] = False
    return m


def win(agent, cell):
    """Window index of world ``cell`` for an agent at ``agent``."""
    return (cell[0] - agent[0] + 5, cell[1] - agent[1] + 5)


def nonzero(a):
    return {tuple(int(x) for x in i): float(a[tuple(i)]) for i in np.argwhere(a != 0)}


# ---- the 40 official scenes ----------------------------------------------------------------


@pytest.fixture(scope="module")
def scenes():
    if not (REF / "index.json").is_file():
        pytest.skip(f"PRIMAL2 reference observations not found at {REF}")
    index = json.loads((REF / "index.json").read_text())
    out = []
    for s in index["scenes"]:
        z = np.load(REF / s["file"])
        out.append({k: z[k] for k in z.files})
    return out


@pytest.fixture(scope="module")
def scene_outputs(scenes):
    """All 40 scenes in one jit(vmap) call, padded to one shape."""
    shape = tuple(max(s["obstacles"].shape[i] for s in scenes) for i in range(2))
    n = max(len(s["positions"]) for s in scenes)
    padded = [
        _pad_scene(s["obstacles"], s["positions"], s["goals"], s["next_goals"], s["last_positions"], s["still"], shape, n)
        for s in scenes
    ]
    o, p, g, ng, la, st, act = [np.stack(x) for x in zip(*padded)]
    maps, vecs = _batched(o, p, g, la, st, _fields_batched(o, g), _fields_batched(o, ng), act)
    return np.asarray(maps), np.asarray(vecs)


def test_reference_scenes_exact(scenes, scene_outputs):
    maps, vecs = scene_outputs
    assert len(scenes) == 40 and sum(len(s["positions"]) for s in scenes) == 592
    for i, s in enumerate(scenes):
        k = len(s["positions"])
        got, ref = maps[i, :k], s["maps"]
        for c in range(11):
            if c == 4:
                np.testing.assert_allclose(got[:, c], ref[:, c], atol=1e-6, rtol=0, err_msg=f"scene {i} channel 4")
            else:
                np.testing.assert_array_equal(got[:, c], ref[:, c], err_msg=f"scene {i} channel {c}")
        # float32 output: compare with the float32 rounding of the official float64 vector
        np.testing.assert_allclose(vecs[i, :k], s["vectors"].astype(np.float32), atol=1e-6, rtol=0)


def test_reference_scene_coverage(scenes):
    """The scenes exercise what they claim to (guards against testing on empty channels)."""
    allm = np.concatenate([s["maps"] for s in scenes])
    assert (allm[:, 5] == 1).sum() == 146 and (allm[:, 5] == -1).sum() == 17
    assert allm[:, 8:].max() == 4
    assert (np.concatenate([s["vectors"] for s in scenes])[:, 2] == 60).sum() == 28


def test_observe_entry_point_matches_reference_and_batch(scenes, scene_outputs):
    """The unpadded, validated, one-episode entry point == the jit(vmap) batch, padded, bit for bit."""
    maps_b, vecs_b = scene_outputs
    s = scenes[0]
    k = len(s["positions"])
    maps, vecs = observe(s["obstacles"], s["positions"], s["goals"], s["next_goals"], s["last_positions"], s["still"])
    assert maps.shape == (k, 11, 11, 11) and maps.dtype == jnp.float32
    assert vecs.shape == (k, 3) and vecs.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(maps), maps_b[0, :k])
    np.testing.assert_array_equal(np.asarray(vecs), vecs_b[0, :k])
    np.testing.assert_allclose(np.asarray(maps), s["maps"], atol=1e-6, rtol=0)


def test_history_matches_reference_histories(scenes):
    """Replaying the official 30-entry histories through history_update gives (last, still)."""
    for s in scenes[:10]:
        hist_len, h = s["history_len"], s["histories"]
        n = len(hist_len)
        # Replay agent by agent in lockstep: pad short histories at the front with their first cell.
        t = int(hist_len.max())
        seq = np.stack([np.concatenate([np.repeat(h[k, :1], t - hist_len[k], 0), h[k, : hist_len[k]]]) for k in range(n)], 1)
        state = history_init(seq[0])
        for j in range(1, t):
            state = history_update(state, seq[j - 1], seq[j])
        last, still = history_last(state, seq[-1])
        np.testing.assert_array_equal(np.asarray(still), s["still"])
        np.testing.assert_array_equal(np.asarray(last), s["last_positions"])


def test_history_window_is_30_entries():
    p0, p1 = jnp.array([[1, 1]]), jnp.array([[1, 2]])
    st = history_update(history_init(p0), p0, p1)  # [p0, p1]
    for _ in range(28):  # [p0, p1 x 29]: 30 entries, p0 still inside
        st = history_update(st, p1, p1)
    last, still = history_last(st, p1)
    assert not bool(still[0]) and last[0].tolist() == [1, 1]
    st = history_update(st, p1, p1)  # [p1 x 30]
    assert bool(history_last(st, p1)[1][0])


# ---- hand-worked blocking cases on the two-room map ----------------------------------------

# A, then B, with (B's last position or None when still); official goals are irrelevant here.
_TWO_ROOM_CASES = {
    # name: (A, A_last, B, B_last, cell checked, blocking, deltay)
    "B never moved": ((4, 3), None, (4, 7), None, (4, 5), 1, -6),
    "B moves toward A": ((4, 3), None, (4, 7), (4, 8), (4, 5), 1, -6),
    "B moves away": ((4, 3), None, (4, 7), (4, 6), (4, 5), 0, -6),
    "B on far endpoint": ((4, 3), (4, 2), (4, 10), (4, 11), (4, 5), -1, -6),
    "mirror": ((4, 11), (4, 12), (4, 4), (4, 3), (4, 9), -1, 6),
}


@pytest.mark.parametrize("case", list(_TWO_ROOM_CASES))
def test_two_room_blocking_cases(case):
    a, a_last, b, b_last, cell, blk, dy = _TWO_ROOM_CASES[case]
    pos = np.array([a, b])
    last = np.array([a if a_last is None else a_last, b if b_last is None else b_last])
    goals, ngoals = np.array([(7, 13), (1, 1)]), np.array([(1, 2), (2, 2)])
    kw = {}
    if case == "mirror":  # the entry point with explicit fields (same unit BFS) gives the same
        kw = dict(fields=np.asarray(cost2go.distance_fields_jit(_two_room_map(), goals)),
                  next_fields=np.asarray(cost2go.distance_fields_jit(_two_room_map(), ngoals)))
    maps, _ = observe(_two_room_map(), pos, goals, ngoals, last, np.all(last == pos, 1), **kw)
    m = np.asarray(maps)[0]
    assert nonzero(m[5]) == ({win(a, cell): blk} if blk else {})
    assert nonzero(m[6]) == {}
    assert nonzero(m[7]) == {win(a, cell): dy}


def test_two_room_corridor_tables():
    t = _tables(_two_room_map())
    w = TW
    # Seed (4,5) walks right first, so EndPoints = [(4,10), (4,4)]; Positions from (4,9) to (4,5).
    assert np.asarray(t.order)[4, 5:10].tolist() == [4, 3, 2, 1, 0]
    assert np.asarray(t.stop_side)[4, 9] == 0 and np.asarray(t.stop_side)[4, 5] == 1
    assert np.asarray(t.far)[4, 9] == 4 * w + 4 and np.asarray(t.far)[4, 5] == 4 * w + 10
    assert np.asarray(t.delta)[4, 5].tolist() == [0, -6] and np.asarray(t.delta)[4, 9].tolist() == [0, 6]
    assert np.asarray(t.kind)[4, 4] == 2 and np.asarray(t.kind)[4, 10] == 2 and np.asarray(t.kind)[4, 3] == 0


# ---- hand-computed channels -------------------------------------------------------------------


def test_rank_normalisation_and_vector():
    """One free row: distances 3,2,1,0,1,2 in the window -> ranks 1, 2/3, 1/3, 0, 1/3, 2/3."""
    m = np.ones((3, 9), bool)
    m[1, 1:8] = False
    maps, vec = _obs(m, [(1, 1)], [(1, 4)])
    ch4 = maps[0, 4]
    exp = np.full((11, 11), -1.0, np.float32)
    exp[5, 5:11] = [1, 2 / 3, 1 / 3, 0, 1 / 3, 2 / 3]  # col 7 (value 3) is outside the window
    np.testing.assert_allclose(ch4, exp, atol=1e-7, rtol=0)
    np.testing.assert_allclose(vec[0], [0, 1, 3], atol=1e-7)
    assert nonzero(maps[0, 1]) == {(5, 8): 1.0}  # own goal
    assert maps[0, 3][5, 4] == 1 and maps[0, 3][0, 0] == 1 and maps[0, 3][5, 5] == 0  # obstacles, off map


def test_rank_normalisation_weighted_fields_and_duplicates():
    """Given (non-unit) fields: dense ranks over distinct positive values, duplicates share a rank."""
    m = np.ones((3, 7), bool)
    m[1, 1:6] = False
    f = np.full((1, 3, 7), np.inf, np.float32)
    f[0, 1, 1:6] = [2.5, 0.0, 2.5, 7.25, 0.5]
    maps, _ = _obs(m, [(1, 2)], [(1, 2)], fields=f)
    np.testing.assert_allclose(maps[0, 4][5, 4:9], [2 / 3, 0, 2 / 3, 1, 1 / 3], atol=1e-7)


def test_vector_and_own_goal():
    m = np.pad(np.zeros((12, 12), bool), 1, constant_values=True)
    maps, vec = _obs(m, [(1, 1), (2, 5)], [(4, 5), (2, 5)])
    np.testing.assert_allclose(vec[0], [0.6, 0.8, 5.0], atol=1e-6)
    np.testing.assert_array_equal(vec[1], [0, 0, 0])
    assert nonzero(maps[0, 1]) == {(8, 9): 1.0}
    assert nonzero(maps[1, 1]) == {(5, 5): 1.0}


def test_goals_of_visible_agents_clamped():
    m = np.pad(np.zeros((13, 13), bool), 1, constant_values=True)  # free 1..13
    a = (7, 7)
    pos = [a, (7, 10), (4, 4), (13, 13), (9, 7)]
    goals = [(1, 1), (1, 13), (2, 13), (8, 8), (7, 9)]
    maps, _ = _obs(m, pos, goals)
    # (1,13) clamps to window row 2 / col 12 -> (0, 10); (2,13) -> (0, 10) too (still 1);
    # agent 3 at (13,13) is outside the window, so its goal (8,8) is not drawn; (7,9) is inside.
    assert nonzero(maps[0, 2]) == {(0, 10): 1.0, win(a, (7, 9)): 1.0}
    assert nonzero(maps[0, 1]) == {}  # own goal (1,1) outside the window: not projected
    assert nonzero(maps[0, 0]) == {(5, 5): 1.0, win(a, (7, 10)): 1.0, win(a, (4, 4)): 1.0, win(a, (9, 7)): 1.0}


def test_future_occupancy_sums():
    """Union of tie-optimal shortest-path cells per step, summed over the other agents."""
    m = np.pad(np.zeros((9, 9), bool), 1, constant_values=True)  # free rows/cols 1..9
    a = (5, 1)
    pos = [a, (3, 3), (3, 5), (7, 4), (8, 5)]
    goals = [(1, 9), (5, 5), (5, 3), (5, 4), (8, 4)]
    # agent 3 reaches its goal (5,4) at t+2, then follows its next goal (5,8): (5,5) at t+3;
    # agent 4 reaches (8,4) at t+1 and its next goal is that cell, so it repeats it.
    ngoals = [(1, 8), (1, 1), (1, 1), (5, 8), (8, 4)]
    maps, _ = _obs(m, pos, goals, ngoals)
    exp = [
        {(4, 3): 1, (3, 4): 2, (4, 5): 1, (6, 4): 1, (8, 4): 1},
        {(5, 3): 1, (4, 4): 2, (3, 5): 1, (5, 5): 1, (3, 3): 1, (5, 4): 1, (8, 4): 1},
        {(5, 4): 2, (4, 5): 1, (4, 3): 1, (5, 5): 1, (8, 4): 1},
    ]
    for t in range(3):
        assert nonzero(maps[0, 8 + t]) == {win(a, c): float(v) for c, v in exp[t].items()}, t
    # The observer's own prediction is excluded: agent 1 sees only agent 2 on (3,4) at t+1.
    assert maps[1, 8][win((3, 3), (3, 4))] == 1


def test_future_occupancy_on_weighted_fields():
    """STEAM-style fields (entering cost 5 on one cell): the official J - 1 successors where they
    exist (the detour), steepest descent where the optimal next cell costs more than 1."""
    m = np.pad(np.zeros((7, 7), bool), 1, constant_values=True)
    w = np.ones((2, 9, 9), np.float32)
    w[1, 3, 4] = 5.0
    goals = np.array([(6, 2), (3, 5)])
    f = np.asarray(cost2go.weighted_distance_fields_jit(m, goals, w))
    assert f[1, 3, 3] == 4 and f[1, 3, 4] == 1  # detour 4 beats 5 + 1
    o = (6, 1)
    maps, _ = _obs(m, [o, (3, 3)], goals, fields=f)
    exp = [{(2, 3), (4, 3)}, {(2, 4), (4, 4)}, {(2, 5), (3, 4), (4, 5)}]
    for t in range(3):
        assert nonzero(maps[0, 8 + t]) == {win(o, c): 1.0 for c in exp[t]}, t
    # a 1-wide corridor: the penalised cell (1,2) must be entered; J(1,1) = 7, J(1,2) = 2
    m = np.ones((3, 6), bool)
    m[1, 1:5] = False
    w = np.ones((2, 3, 6), np.float32)
    w[1, 1, 2] = 5.0
    goals = np.array([(1, 3), (1, 4)])
    f = np.asarray(cost2go.weighted_distance_fields_jit(m, goals, w))
    o = (1, 4)
    maps, _ = _obs(m, [o, (1, 1)], goals, fields=f)
    for t, c in enumerate([(1, 2), (1, 3), (1, 4)]):
        assert nonzero(maps[0, 8 + t]) == {win(o, c): 1.0}, t


def _blocking_map():
    """3-wide rooms (cols 1-3 and 6-8) joined by a 2-cell corridor (3,4)-(3,5) between the
    junctions W = (3,3) and E = (3,6); a dead end (5,3)-(6,3) hangs below the junction (4,3)."""
    return grid(
        [
            "##########",
            "#...##...#",
            "#...##...#",
            "#........#",
            "#...##...#",
            "###.######",
            "###.######",
            "##########",
        ]
    )


def test_blocking_tables_of_hand_map():
    t = _tables(_blocking_map())
    st = t.stop_side
    # seed (3,4) walks right first: EndPoints [E, W], Positions [(3,5), (3,4)].
    assert st[3, 5] == 0 and st[3, 4] == 1
    assert t.delta[3, 5].tolist() == [0, 3] and t.delta[3, 4].tolist() == [0, -3]
    assert t.far[3, 5] == 3 * TW + 3 and t.far[3, 4] == 3 * TW + 6
    # dead end: one stopping point (5,3), no deltas
    assert st[5, 3] == 0 and st[6, 3] == -1 and t.n_endpoints[5, 3] == 1
    assert t.delta[5, 3].tolist() == [0, 0]
    assert t.kind[3, 3] == 2 and t.kind[3, 6] == 2 and t.kind[4, 3] == 2
    assert (t.label[1:5, [1, 2, 3, 6, 7, 8]] == -1).all()  # room corners are not corridors
    assert (t.stop_side >= 0).sum() == 3


def test_blocking_plus_zero_minus_and_deltas():
    m = _blocking_map()
    o = (4, 3)  # within 2 moves: the dead-end entry (5,3) and the corridor's west entry (3,4)
    maps, _ = _obs(m, [o], [(1, 1)])
    assert nonzero(maps[0, 5]) == {}  # empty: 0, deltas only at the two-endpoint entry
    assert nonzero(maps[0, 6]) == {} and nonzero(maps[0, 7]) == {win(o, (3, 4)): -3.0}
    # anyone inside the dead end -> +1 at its entry; another agent on the far endpoint E -> -1
    maps, _ = _obs(m, [o, (6, 3), (3, 6)], [(1, 1), (6, 3), (1, 7)])
    assert nonzero(maps[0, 5]) == {win(o, (5, 3)): 1.0, win(o, (3, 4)): -1.0}
    # an agent on the last cell (3,5) of the west-side scan: from inside (last (3,4)) the scan
    # stops and E is empty -> 0; from the far endpoint (last E) -> +1
    maps, _ = _obs(m, [o, (3, 5)], [(1, 1), (1, 7)], last=[o, (3, 4)])
    assert nonzero(maps[0, 5]) == {}
    maps, _ = _obs(m, [o, (3, 5)], [(1, 1), (1, 7)], last=[o, (3, 6)])
    assert nonzero(maps[0, 5]) == {win(o, (3, 4)): 1.0}
    # The observer on W sees both entries; at (3,5) the far endpoint is the observer itself -> 0,
    # at (3,4) the far endpoint E holds another agent -> -1.
    w_ = (3, 3)
    maps, _ = _obs(m, [w_, (3, 6)], [(1, 1), (1, 7)])
    assert nonzero(maps[0, 5]) == {win(w_, (3, 4)): -1.0}
    assert nonzero(maps[0, 7]) == {win(w_, (3, 4)): -3.0, win(w_, (3, 5)): 3.0}
    # an agent inside the corridor sees nothing of its own corridor
    maps, _ = _obs(m, [(3, 4), (3, 6)], [(1, 7), (1, 1)])
    assert nonzero(maps[0, 5]) == {} and nonzero(maps[0, 7]) == {}


# ---- corridor edge cases ----------------------------------------------------------------------


def _ring_map():
    """A ring (no junction) on the left and an isolated 3-cell segment on the right: both make the
    official get_corridors raise IndexError."""
    return grid(["#########", "#...#####", "#.#.#...#", "#...#####", "#########"])


def _adjacent_endpoints_map():
    """A corridor whose endpoints (2,3) and (3,3) are 4-adjacent: the official code raises
    ValueError ('(3, 3) is not in list')."""
    return grid(["########", "####...#", "#......#", "#.#....#", "#...####", "########"])


def _loop_map():
    """A loop through the single junction (2,3): the official code keeps the DFS preorder."""
    return grid(["######", "#...##", "#.#..#", "#...##", "######"])


def test_endpointless_corridors_are_not_corridors():
    m = _ring_map()
    t = _tables(m)
    assert (np.asarray(t.label) == -1).all() and (np.asarray(t.stop_side) == -1).all()
    assert (np.asarray(t.kind)[~m] == 0).all()
    maps, _ = _obs(m, [(1, 1), (1, 3), (2, 5)], [(3, 3), (3, 1), (2, 7)], last=[(1, 2), (2, 3), (2, 6)])
    assert np.isfinite(maps).all()
    assert (maps[:, 5:8] == 0).all()
    assert maps[0, 8][win((1, 1), (2, 3))] == 1  # other channels work as usual


def test_adjacent_endpoints_get_the_path_order():
    t = _tables(_adjacent_endpoints_map())
    order = np.asarray(t.order)
    cells = [(2, 2), (2, 1), (3, 1), (4, 1), (4, 2), (4, 3)]
    assert [order[c] for c in cells] == [0, 1, 2, 3, 4, 5]
    assert np.asarray(t.stop_side)[2, 2] == 0 and np.asarray(t.stop_side)[4, 3] == 1
    assert np.asarray(t.delta)[2, 2].tolist() == [-1, 0] and np.asarray(t.delta)[4, 3].tolist() == [1, 0]
    # blocking works there: seen from the endpoint (3,3), both entries are within 2 moves and an
    # agent inside that never moved blocks both
    o = (3, 3)
    maps, _ = _obs(_adjacent_endpoints_map(), [o, (4, 1)], [(1, 6), (2, 1)])
    assert nonzero(maps[0, 5]) == {win(o, (2, 2)): 1.0, win(o, (4, 3)): 1.0}
    assert nonzero(maps[0, 6]) == {win(o, (2, 2)): -1.0, win(o, (4, 3)): 1.0}


def test_loop_through_one_junction_keeps_official_order():
    t = _tables(_loop_map())
    w = TW
    order = np.asarray(t.order)
    # official Positions: [(1,1),(1,2),(1,3),(2,1),(3,1),(3,2),(3,3)], StoppingPoints (1,1), (3,3)
    cells = [(1, 1), (1, 2), (1, 3), (2, 1), (3, 1), (3, 2), (3, 3)]
    assert [order[c] for c in cells] == list(range(7))
    assert np.asarray(t.nxt)[1, 3] == 2 * w + 1 and np.asarray(t.prv)[2, 1] == 1 * w + 3  # the jump
    assert np.asarray(t.stop_side)[1, 1] == 0 and np.asarray(t.stop_side)[3, 3] == 1
    assert (np.asarray(t.delta) == 0).all()


def test_corridor_tables_jax_equals_host_reference():
    """Random maps (many with rings, isolated segments, adjacent endpoints, loops) and PRIMAL2
    mazes: the jitted tables equal the literal host DFS field by field."""
    from steam_jax.maps import parse_map, primal2_maze_map

    rng = np.random.default_rng(0)
    maps = [rng.random((TW, TW)) < rng.uniform(0.1, 0.45) for _ in range(40)]
    for seed in range(6):
        mz = parse_map(primal2_maze_map(seed, env_size=10, wall_components=(1, 6), obstacle_density=(0.2, 0.8))).obstacles
        maps.append(np.pad(mz, ((0, TW - mz.shape[0]), (0, TW - mz.shape[1])), constant_values=True))
    for extra in (_ring_map(), _loop_map(), _adjacent_endpoints_map(), _blocking_map()):
        maps.append(np.pad(extra, ((0, TW - extra.shape[0]), (0, TW - extra.shape[1])), constant_values=True))
    got = _tables_batched(np.stack(maps))
    for i, o in enumerate(maps):
        ref = corridor_tables_reference(o)
        for name, x, y in zip(ref._fields, got, ref):
            np.testing.assert_array_equal(np.asarray(x)[i], y, err_msg=f"map {i} field {name}")
    assert sum(int((np.asarray(got.stop_side)[i] >= 0).sum()) for i in range(len(maps))) > 50


def test_padding_and_no_border_are_equivalent():
    """POGEMA maps have no border: off-map counts as obstacle, so the bordered map, the bare map and
    the padded map give the same tables (up to the coordinate shift) and observations."""
    inner = _blocking_map()[1:-1, 1:-1]
    t_in = _tables(inner)
    t_b = _tables(_blocking_map())
    assert (np.asarray(t_b.stop_side)[1:-1, 1:-1] == np.asarray(t_in.stop_side)).all()
    assert (np.asarray(t_b.delta)[1:-1, 1:-1] == np.asarray(t_in.delta)).all()
    m1, v1 = _obs(_blocking_map(), [(3, 3), (6, 3)], [(1, 1), (6, 3)])
    m2, v2 = _obs(inner, [(2, 2), (5, 2)], [(0, 0), (5, 2)])
    assert (m1[0, 5:8] != 0).any()
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_array_equal(v1, v2)


def test_isolated_agent_on_goal_does_not_crash():
    """No positive distance in the window (the official code divides by zero) and a next goal equal
    to the goal (the official prediction has no cell to repeat): defined results."""
    m = np.ones((5, 5), bool)
    m[2, 2] = False
    maps, vec = _obs(m, [(2, 2)], [(2, 2)])
    exp4 = np.full((11, 11), -1.0)
    exp4[5, 5] = 0
    np.testing.assert_array_equal(maps[0, 4], exp4)
    assert (maps[0, 8:] == 0).all() and (vec[0] == 0).all()


def test_inactive_agents_are_invisible():
    m = np.pad(np.zeros((7, 7), bool), 1, constant_values=True)
    maps, _ = _obs(m, [(4, 4), (4, 5)], [(1, 1), (7, 7)], active=[True, False])
    assert nonzero(maps[0, 0]) == {(5, 5): 1.0}
    assert (maps[0, 2] == 0).all() and (maps[0, 8:] == 0).all()
    maps, _ = _obs(m, [(4, 4), (4, 5)], [(1, 1), (7, 7)])
    assert maps[0, 0][5, 6] == 1 and maps[0, 2][8, 8] == 1
    assert nonzero(maps[0, 8]) == {win((4, 4), (5, 5)): 1.0, win((4, 4), (4, 6)): 1.0}


# ---- bad input ----------------------------------------------------------------------------------


def _good():
    m = _two_room_map()
    return dict(
        obstacles=m,
        positions=np.array([(4, 3), (4, 7)]),
        goals=np.array([(1, 1), (1, 12)]),
        next_goals=np.array([(2, 2), (2, 12)]),
        last_positions=np.array([(4, 3), (4, 7)]),
        still=np.array([True, True]),
    )


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(obstacles=np.zeros((3, 3, 3), bool)), "obstacles"),
        (dict(positions=np.array([(4, 3)])), "goals must have shape"),  # N from positions
        (dict(positions=np.array([4, 3])), "positions"),
        (dict(positions=np.array([(4, 3), (9, 7)])), "outside the"),
        (dict(positions=np.array([(4, 3), (-1, 7)])), "outside the"),
        (dict(positions=np.array([(4, 3), (0, 0)])), "obstacle"),
        (dict(positions=np.array([(4, 3), (4, 3)])), "distinct"),
        (dict(goals=np.array([(1, 1)])), "goals"),
        (dict(next_goals=np.array([(1, 1), (1, 40)])), "outside the"),
        (dict(last_positions=np.array([(4, 3), (4, 8)])), "still"),
        (dict(still=np.array([True])), "still"),
        (dict(still=np.array([False, True])), "still"),
        (dict(fields=np.zeros((2, 9, 14), np.float32)), "fields"),
        (dict(fields=np.full((2, 9, 15), -1.0, np.float32)), "negative"),
        (dict(next_fields=np.full((2, 9, 15), np.nan, np.float32)), "NaN"),
    ],
)
def test_bad_input_raises(change, match):
    kw = _good()
    kw.update(change)
    with pytest.raises(ValueError, match=match):
        observe(**kw)
