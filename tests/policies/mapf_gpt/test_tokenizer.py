"""MAPF-GPT tokenizer: hand-computed scenes and a slow plain-Python reference of the official one.

The reference (``ref_tokenize``) restates the tokenizer of the official MAPF-GPT code literally, with
the official generator's integer conventions: it works on a POGEMA-style *padded* grid (ring of
obstacles, free-but-disconnected cells beyond, radius 5), runs its own Python BFS from each goal,
uses 65535 as the "unreachable" cost like the C++ uint16 matrices, and orders neighbours by sorting
(distance, index) tuples. The JAX tokenizer gets the *unpadded* map and cost2go fields instead.
"""

from __future__ import annotations

from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from steam_jax import cost2go
from steam_jax.policies.mapf_gpt import tokenize, tokenize_batch
from conftest import SHARED  # the one place ../shared is resolved

R = 5
UNREACH = 65535
MAPS_DIR = SHARED / "benchmark-maps"


# ----------------------------------------------------------------------------------------------
# Plain-Python reference
# ----------------------------------------------------------------------------------------------
def pogema_pad(obstacles: np.ndarray, r: int = R) -> np.ndarray:
    """POGEMA's global_obstacles: map at offset r, obstacle ring around it, free cells beyond."""
    h, w = obstacles.shape
    g = np.zeros((h + 2 * r, w + 2 * r), np.int64)
    g[r - 1 : r + h + 1, r - 1 : r + w + 1] = 1
    g[r : r + h, r : r + w] = obstacles
    return g


def bfs(grid, src):
    h, w = len(grid), len(grid[0])
    d = [[UNREACH] * w for _ in range(h)]
    d[src[0]][src[1]] = 0
    q = deque([tuple(src)])
    while q:
        r, c = q.popleft()
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nr, nc = r + dr, c + dc
            if 0 <= nr < h and 0 <= nc < w and grid[nr][nc] == 0 and d[nr][nc] == UNREACH:
                d[nr][nc] = d[r][c] + 1
                q.append((nr, nc))
    return d


def ref_tokenize(grid, pos, goals, hist, active=None, variant="inference", costs=None):
    """grid: padded (list of lists, 1 = obstacle); pos/goals: padded (row, col) lists; hist: lists
    of 5 actions (-1 = none); costs: optional per-agent padded cost matrices (UNREACH = unreachable),
    else BFS from each goal. Returns list of 256-token lists."""
    n = len(pos)
    active = [True] * n if active is None else list(active)
    costs = [bfs(grid, goals[i]) for i in range(n)] if costs is None else costs
    vocab = {v: v + 20 for v in range(-20, 21)}
    vocab[-80], vocab[-40], vocab[40] = 41, 42, 43
    act_tok = {-1: 44, 0: 45, 1: 46, 2: 47, 3: 48, 4: 49}

    def greedy(j):
        r, c = pos[j]
        cur = costs[j][r][c]
        bits = ""
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nb = costs[j][r + dr][c + dc]
            bits += "1" if (nb >= 0 and cur > nb) else "0"
        return 50 + int(bits, 2)

    out = []
    for i in range(n):
        r0, c0 = pos[i]
        mid = costs[i][r0][c0]
        toks = []
        for dr in range(-R, R + 1):
            for dc in range(-R, R + 1):
                v = costs[i][r0 + dr][c0 + dc]
                if v == UNREACH:
                    toks.append(vocab[-80])
                    continue
                v = round(v - mid)
                toks.append(vocab[40] if v > 20 else vocab[-40] if v < -20 else vocab[v])
        if variant == "inference":
            cand = [(abs(pos[j][0] - r0) + abs(pos[j][1] - c0), j) for j in range(n)
                    if abs(pos[j][0] - r0) <= R and abs(pos[j][1] - c0) <= R and (active[j] or j == i)]
        else:
            mine = bfs(grid, pos[i])
            cand = [(mine[pos[j][0]][pos[j][1]], j) for j in range(n)
                    if abs(pos[j][0] - r0) <= R and abs(pos[j][1] - c0) <= R and (active[j] or j == i)
                    and mine[pos[j][0]][pos[j][1]] != UNREACH]
        cand.sort()
        for _, j in cand[:13]:
            clamp = lambda x: max(-20, min(20, x))  # noqa: E731
            toks += [vocab[pos[j][0] - r0], vocab[pos[j][1] - c0],
                     vocab[clamp(goals[j][0] - r0)], vocab[clamp(goals[j][1] - c0)]]
            toks += [act_tok[a] for a in hist[j]]
            toks.append(greedy(j))
        toks += [66] * (256 - len(toks))
        out.append(toks)
    return out


def ref_from_unpadded(obstacles, positions, goals, history, active=None, variant="inference"):
    grid = pogema_pad(np.asarray(obstacles, np.int64)).tolist()
    p = (np.asarray(positions) + R).tolist()
    g = (np.asarray(goals) + R).tolist()
    return np.array(ref_tokenize(grid, p, g, np.asarray(history).tolist(), active, variant), np.int32)


# ----------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------
def fields_of(obstacles, goals):
    return cost2go.distance_fields(jnp.asarray(obstacles), jnp.asarray(goals, jnp.int32))


def tok(obstacles, positions, goals, history=None, active=None, variant="inference", fields=None):
    positions = np.asarray(positions, np.int32)
    goals = np.asarray(goals, np.int32)
    history = -np.ones((len(positions), 5), np.int32) if history is None else np.asarray(history, np.int32)
    fields = fields_of(obstacles, goals) if fields is None else fields
    return np.asarray(tokenize(np.asarray(obstacles, bool), positions, goals, fields, history,
                               active=active, variant=variant))


def window(tokens_row):
    return tokens_row[:121].reshape(11, 11)


def slots(tokens_row):
    return tokens_row[121:251].reshape(13, 10)


def parse_map(text):
    rows = [r for r in text.split("\n") if r]
    return np.array([[ch == "#" for ch in r] for r in rows], bool)


# ----------------------------------------------------------------------------------------------
# Hand-built scenes
# ----------------------------------------------------------------------------------------------
def test_single_agent_in_corner_walls_at_borders_and_empty_history():
    # 3x4 map, agent at (0, 0), goal (2, 3). D(cell) = (2 - r) + (3 - c); D(agent) = 5.
    obs = np.zeros((3, 4), bool)
    t = tok(obs, [[0, 0]], [[2, 3]])[0]
    want = np.full((11, 11), 41)
    for r in range(3):
        for c in range(4):
            want[5 + r, 5 + c] = 20 + ((2 - r) + (3 - c) - 5)
    np.testing.assert_array_equal(window(t), want)
    assert window(t)[5, 5] == 20
    # slot 0: self (0, 0), goal offset (2, 3), history n x5, greedy: down + right = 0101 -> 55.
    np.testing.assert_array_equal(slots(t)[0], [20, 20, 22, 23, 44, 44, 44, 44, 44, 55])
    assert (slots(t)[1:] == 66).all()
    assert (t[251:] == 66).all()


def test_unreachable_cells_and_obstacles_are_41_and_greedy_ignores_them():
    # A wall column splits the map; the right part is unreachable from the goal at (0, 0).
    obs = parse_map("..#..\n..#..\n.....\n")
    obs[2, 2] = True  # close the gap: column 2 is a full wall
    t = tok(obs, [[1, 1]], [[0, 0]])[0]
    w = window(t)
    # Map rows 0..2 -> window rows 4..6; cols 0..4 -> window cols 4..8.
    # D(r, c) = r + c on the left part, D(agent) = 2.
    np.testing.assert_array_equal(w[4, 4:9], [18, 19, 41, 41, 41])
    np.testing.assert_array_equal(w[5, 4:9], [19, 20, 41, 41, 41])
    np.testing.assert_array_equal(w[6, 4:9], [20, 21, 41, 41, 41])
    assert (w[:4] == 41).all() and (w[7:] == 41).all() and (w[:, :4] == 41).all() and (w[:, 9:] == 41).all()
    # greedy at (1, 1) with D = 2: up (0,1) D=1 -> 1, down (2,1) D=3 -> 0, left (1,0) D=1 -> 1,
    # right (1,2) wall -> 0: "1010" = 10 -> 60.
    assert slots(t)[0, 9] == 60


def test_agent_unreachable_from_its_goal():
    # Agent in a sealed pocket, goal elsewhere: the official C++ subtracts its 65535 sentinel, so
    # finite cells (none here besides the sealed ones) clamp to -40; the pocket itself is unreachable.
    obs = parse_map(".#...\n##...\n.....\n")
    t = tok(obs, [[0, 0]], [[2, 4]])[0]
    w = window(t)
    assert w[5, 5] == 41  # own cell unreachable from the goal -> 41 like any unreachable cell
    # cells reachable from the goal: D finite, centre unreachable -> below -20 -> 42
    assert w[5, 7] == 42 and w[7, 9] == 42
    assert slots(t)[0, 9] == 50  # no finite neighbour
    ref = ref_from_unpadded(obs, [[0, 0]], [[2, 4]], -np.ones((1, 5), int))
    np.testing.assert_array_equal(t, ref[0])


def test_more_than_13_agents_in_view_manhattan_order_and_history():
    # 20 agents on an open 7x7 map, observer 0 in the centre: all within the 11x11 square.
    obs = np.zeros((7, 7), bool)
    cells = [(3, 3), (3, 4), (2, 3), (4, 4), (0, 0), (3, 1), (6, 6), (1, 3), (3, 5), (5, 3),
             (2, 2), (0, 6), (6, 0), (4, 2), (3, 6), (1, 1), (5, 5), (0, 3), (6, 3), (3, 0)]
    goals = [(0, 0)] * 0 + [(r, c) for (r, c) in reversed(cells)]
    n = len(cells)
    rng = np.random.default_rng(3)
    hist = rng.integers(-1, 5, size=(n, 5))
    t = tok(obs, cells, goals, history=hist)[0]
    # Hand order: Manhattan distance from (3, 3), ties by index.
    dist = {j: abs(r - 3) + abs(c - 3) for j, (r, c) in enumerate(cells)}
    # d=0: 0; d=1: 1 (3,4), 2 (2,3); d=2: 3 (4,4), 5 (3,1), 7 (1,3), 8 (3,5), 9 (5,3), 10 (2,2), 13 (4,2);
    # d=3: 14 (3,6), 17 (0,3), 18 (6,3), 19 (3,0) -> only 13 slots: the first two of d=3 are 14, 17.
    order = [0, 1, 2, 3, 5, 7, 8, 9, 10, 13, 14, 17, 18]
    assert order == sorted(range(n), key=lambda j: (dist[j], j))[:13]
    s = slots(t)
    for k, j in enumerate(order):
        r, c = cells[j]
        gr, gc = goals[j]
        assert s[k, 0] == 20 + r - 3 and s[k, 1] == 20 + c - 3
        assert s[k, 2] == 20 + gr - 3 and s[k, 3] == 20 + gc - 3
        np.testing.assert_array_equal(s[k, 4:9], [44 if a < 0 else 45 + a for a in hist[j]])
    np.testing.assert_array_equal(t, ref_from_unpadded(obs, cells, goals, hist)[0])


def test_goal_offsets_clamped_beyond_20_and_out_of_view_agents_hidden():
    # 1 x 40 corridor. Agent 0 at col 2, goal col 39 (offset +37 -> clamp 20 -> id 40).
    obs = np.zeros((1, 40), bool)
    pos = [[0, 2], [0, 7], [0, 8], [0, 30]]
    goals = [[0, 39], [0, 0], [0, 35], [0, 31]]
    t = tok(obs, pos, goals)
    s0 = slots(t[0])
    np.testing.assert_array_equal(s0[0, :4], [20, 20, 20, 40])
    np.testing.assert_array_equal(s0[1, :4], [20, 25, 20, 18])  # agent 1 at +5, goal offset -2
    assert (s0[2:] == 66).all()  # agent 2 is 6 columns away: outside the square
    # agent 3 at col 30 sees agent 0's goal? no: only agents in view; its own goal offset +1.
    np.testing.assert_array_equal(slots(t[3])[0, :4], [20, 20, 20, 21])
    # agent 1 (col 7) sees 0 (-5) and 2 (+1): order by Manhattan: self, 2, 0; goal of 0 offset +32 -> 40.
    s1 = slots(t[1])
    np.testing.assert_array_equal(s1[1, :4], [20, 21, 20, 40])
    np.testing.assert_array_equal(s1[2, :4], [20, 15, 20, 40])
    # cost window of agent 0 along the corridor: D = 39 - c, centre 37 -> v = 2 - dc, row 5 only.
    w = window(t[0])
    np.testing.assert_array_equal(w[5, :3], [41, 41, 41])  # cols -3..-1 are off the map
    np.testing.assert_array_equal(w[5, 3:], [20 + (2 - (c - 2)) - 2 for c in range(0, 8)])


def test_weighted_fields_round_half_even_and_clamp_plus_minus_40():
    obs = np.zeros((1, 11), bool)
    f = np.array([[[10.0, 0.5, 1.5, 2.5, 30.0, 40.2, 2.4, 2.6, -30.0, np.inf, 1.0]]], np.float32)
    # agent at col 5 (D = 40.2); window row 5 covers cols 0..10.
    t = tok(obs, [[0, 5]], [[0, 0]], fields=jnp.asarray(f))[0]
    diffs = f[0, 0] - f[0, 0, 5]
    want = []
    for d in diffs:
        if not np.isfinite(d):
            want.append(41)
            continue
        v = round(float(d))
        want.append(43 if v > 20 else 42 if v < -20 else v + 20)
    np.testing.assert_array_equal(window(t)[5], want)
    assert window(t)[5, 5] == 20
    # explicit: 40.2 - 30 = -10.2 -> -10 -> 10; 0.5 - 40.2 -> 42; rounding at .5: see next
    f2 = np.array([[[1.5, 0.0, 2.5, 7.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]], np.float32)
    t2 = tok(obs, [[0, 1]], [[0, 0]], fields=jnp.asarray(f2))[0]
    # diffs 1.5 -> 2 (half to even), 2.5 -> 2, 7.5 -> 8
    np.testing.assert_array_equal(window(t2)[5, 4:8], [22, 20, 22, 28])
    # greedy with floats: neighbours left 1.5 > 0? cur = 0.0 -> no bit; right 2.5 -> no bit.
    assert slots(t2)[0, 9] == 50


def test_active_mask_hides_inactive_agents_but_not_self():
    obs = np.zeros((5, 5), bool)
    pos = [[2, 2], [2, 3], [1, 2]]
    goals = [[0, 0], [4, 4], [0, 4]]
    act = np.array([True, False, True])
    t = tok(obs, pos, goals, active=act)
    s = slots(t[0])
    np.testing.assert_array_equal(s[1, :2], [19, 20])  # agent 2 (up), agent 1 hidden
    assert (s[2:] == 66).all()
    s1 = slots(t[1])  # the inactive agent still gets an observation with itself in slot 0
    np.testing.assert_array_equal(s1[0, :2], [20, 20])
    ref = ref_from_unpadded(obs, pos, goals, -np.ones((3, 5), int), active=act.tolist())
    np.testing.assert_array_equal(t, ref)


def test_training_variant_orders_by_path_distance_and_drops_unreachable():
    # Observer at (1, 1); agent 1 at (1, 3) behind a wall (path distance 6); agent 2 at (3, 1)
    # (distance 2, Manhattan 2); agent 3 at (0, 4) in a sealed cell (unreachable).
    obs = parse_map(".....\n..#.#\n..#.#\n.....\n")
    obs[0, 3] = True  # seal (0, 4): neighbours (0, 3) and (1, 4) are walls
    pos = [[1, 1], [1, 3], [3, 1], [0, 4]]
    goals = [[3, 4], [3, 0], [0, 0], [0, 4]]
    t_inf = tok(obs, pos, goals)
    t_tr = tok(obs, pos, goals, variant="training")
    # inference: Manhattan 1,3 -> 2 (dist 2, index 1 < 2 tie on distance 2): order self, 1, 2, 3
    np.testing.assert_array_equal(slots(t_inf[0])[:4, :2], [[20, 20], [20, 22], [22, 20], [19, 23]])
    # training: self, 2 (path 2), 1 (path 2+... = 6), 3 dropped
    np.testing.assert_array_equal(slots(t_tr[0])[:3, :2], [[20, 20], [22, 20], [20, 22]])
    assert (slots(t_tr[0])[3:] == 66).all()
    hist = -np.ones((4, 5), int)
    np.testing.assert_array_equal(t_tr, ref_from_unpadded(obs, pos, goals, hist, variant="training"))
    np.testing.assert_array_equal(t_inf, ref_from_unpadded(obs, pos, goals, hist))


def test_obstacle_padding_bottom_right_changes_nothing():
    rng = np.random.default_rng(5)
    obs = rng.random((9, 8)) < 0.2
    free = np.argwhere(~obs)
    sel = free[rng.choice(len(free), 12, replace=False)]
    pos, goals = sel[:6], sel[6:]
    hist = rng.integers(-1, 5, (6, 5))
    a = tok(obs, pos, goals, history=hist)
    big = np.ones((15, 13), bool)
    big[:9, :8] = obs
    b = tok(big, pos, goals, history=hist)
    np.testing.assert_array_equal(a, b)


# ----------------------------------------------------------------------------------------------
# Bad input
# ----------------------------------------------------------------------------------------------
def test_bad_inputs_raise_clear_errors():
    obs = np.zeros((4, 4), bool)
    pos = np.array([[0, 0], [1, 1]], np.int32)
    goals = np.array([[3, 3], [2, 2]], np.int32)
    f = np.asarray(fields_of(obs, goals))
    h = -np.ones((2, 5), np.int32)
    with pytest.raises(ValueError, match="fields must have shape"):
        tokenize(obs, pos, goals, f[:1], h)
    with pytest.raises(ValueError, match="history must have shape"):
        tokenize(obs, pos, goals, f, h[:, :4])
    with pytest.raises(ValueError, match="outside the 4x4 map"):
        tokenize(obs, np.array([[0, 0], [4, 1]], np.int32), goals, f, h)
    with pytest.raises(ValueError, match="history must hold actions"):
        tokenize(obs, pos, goals, f, h + 6)
    with pytest.raises(ValueError, match="unknown tokenizer variant"):
        tokenize(obs, pos, goals, f, h, variant="paper")
    with pytest.raises(ValueError, match="fields must be float"):
        tokenize(obs, pos, goals, f.astype(np.int32), h)


# ----------------------------------------------------------------------------------------------
# Random scenes and benchmark maps vs the reference
# ----------------------------------------------------------------------------------------------
def _random_batch(rng, e, h, w, n, density):
    obs = np.zeros((e, h, w), bool)
    pos = np.zeros((e, n, 2), np.int32)
    goals = np.zeros((e, n, 2), np.int32)
    for k in range(e):
        while True:
            o = rng.random((h, w)) < rng.uniform(*density)
            free = np.argwhere(~o)
            if len(free) >= 2 * n:
                break
        sel = free[rng.choice(len(free), 2 * n, replace=False)]
        obs[k], pos[k], goals[k] = o, sel[:n], sel[n:]
    hist = rng.integers(-1, 5, (e, n, 5)).astype(np.int32)
    active = rng.random((e, n)) < 0.85
    return obs, pos, goals, hist, active


def _compare_batch(obs, pos, goals, hist, active, variant, unpadded_shapes=None):
    fields = jax.jit(jax.vmap(cost2go.distance_fields))(jnp.asarray(obs), jnp.asarray(goals))
    got = np.asarray(tokenize_batch(obs, pos, goals, fields, hist, active=active, variant=variant))
    assert got.shape == pos.shape[:2] + (256,) and got.min() >= 0 and got.max() <= 66
    for k in range(obs.shape[0]):
        o = obs[k] if unpadded_shapes is None else obs[k][: unpadded_shapes[k][0], : unpadded_shapes[k][1]]
        ref = ref_from_unpadded(o, pos[k], goals[k], hist[k], active[k].tolist(), variant)
        np.testing.assert_array_equal(got[k], ref, err_msg=f"scene {k} variant {variant}")
    return got


@pytest.mark.parametrize(
    "e,h,w,n,density,variant",
    [
        (80, 12, 12, 20, (0.0, 0.35), "inference"),
        (60, 9, 15, 30, (0.0, 0.2), "inference"),  # crowded: often > 13 agents in view
        (40, 16, 10, 24, (0.1, 0.4), "training"),
        (30, 6, 6, 3, (0.0, 0.5), "inference"),  # fewer agents than slots, many unreachable goals
    ],
)
def test_random_scenes_match_reference(e, h, w, n, density, variant):
    rng = np.random.default_rng(1000 + h * w + n)
    got = _compare_batch(*_random_batch(rng, e, h, w, n, density), variant)
    # invariants: padding tail, centre token of agents that can reach their goal
    assert (got[..., 251:] == 66).all()


def _load_maps(name, limit):
    path = MAPS_DIR / f"{name}.maps.yaml"
    if not path.exists():
        pytest.skip(f"benchmark maps not found at {path} (expected ../shared/benchmark-maps next to the repo)")
    with open(path) as f:
        maps = yaml.safe_load(f)
    out = []
    for key in sorted(maps)[:limit]:
        rows = [r for r in maps[key].split("\n") if r.strip()]
        out.append(np.array([[ch == "#" for ch in r] for r in rows], bool))
    return out


@pytest.mark.parametrize("name,n,limit", [("01-random", 48, 24), ("02-mazes", 32, 24)])
def test_benchmark_maps_match_reference(name, n, limit):
    maps = _load_maps(name, limit)
    hmax = max(m.shape[0] for m in maps)
    wmax = max(m.shape[1] for m in maps)
    rng = np.random.default_rng(7)
    e = len(maps)
    obs = np.ones((e, hmax, wmax), bool)  # obstacle padding bottom/right for batching
    pos = np.zeros((e, n, 2), np.int32)
    goals = np.zeros((e, n, 2), np.int32)
    for k, m in enumerate(maps):
        obs[k, : m.shape[0], : m.shape[1]] = m
        free = np.argwhere(~m)
        sel = free[rng.choice(len(free), 2 * n, replace=False)]
        pos[k], goals[k] = sel[:n], sel[n:]
    hist = rng.integers(-1, 5, (e, n, 5)).astype(np.int32)
    active = np.ones((e, n), bool)
    _compare_batch(obs, pos, goals, hist, active, "inference", [m.shape for m in maps])


def test_warehouse_map_matches_reference():
    path = MAPS_DIR / "03-warehouse.maps.yaml"
    if not path.exists():
        pytest.skip(f"benchmark maps not found at {path}")
    with open(path) as f:
        text = yaml.safe_load(f)["wfi_warehouse"]
    m = np.array([[ch == "#" for ch in r] for r in text.split("\n") if r.strip()], bool)
    assert m.shape == (33, 46)
    rng = np.random.default_rng(11)
    n = 128
    free = np.argwhere(~m)
    obs = np.stack([m, m])
    pos = np.zeros((2, n, 2), np.int32)
    goals = np.zeros((2, n, 2), np.int32)
    for k in range(2):
        sel = free[rng.choice(len(free), 2 * n, replace=False)]
        pos[k], goals[k] = sel[:n], sel[n:]
    hist = rng.integers(-1, 5, (2, n, 5)).astype(np.int32)
    _compare_batch(obs, pos, goals, hist, np.ones((2, n), bool), "inference")


def test_pogema_padded_grid_rollout_matches():
    """Tokens from POGEMA's own padded global_obstacles / global_xy along a short soft-collision
    rollout (history = chosen actions) equal ours from the unpadded map."""
    pogema = pytest.importorskip("pogema")
    rng = np.random.default_rng(2)
    h, w, n = 9, 11, 16
    o = rng.random((h, w)) < 0.2
    free = np.argwhere(~o)
    sel = free[rng.choice(len(free), 2 * n, replace=False)]
    starts, targets = sel[:n], sel[n:]
    text = "\n".join("".join("#" if x else "." for x in row) for row in o)
    gc = pogema.GridConfig(map=text, agents_xy=starts.tolist(), targets_xy=targets.tolist(),
                           observation_type="MAPF", obs_radius=5, on_target="nothing",
                           collision_system="soft", max_episode_steps=32)
    env = pogema.pogema_v0(grid_config=gc)
    observations, _ = env.reset()
    history = -np.ones((n, 5), np.int64)
    last = -np.ones(n, np.int64)
    fields = fields_of(o, targets)
    for _ in range(6):
        history = np.concatenate([history[:, 1:], last[:, None]], axis=1)
        grid = np.asarray(observations[0]["global_obstacles"]).astype(np.int64)
        np.testing.assert_array_equal(grid, pogema_pad(o))
        gpos = [list(ob["global_xy"]) for ob in observations]
        ggoal = [list(ob["global_target_xy"]) for ob in observations]
        ref = np.array(ref_tokenize(grid.tolist(), gpos, ggoal, history.tolist()), np.int32)
        mine = np.asarray(tokenize(o, np.array(gpos, np.int32) - R, np.array(ggoal, np.int32) - R, fields,
                                   history.astype(np.int32)))
        np.testing.assert_array_equal(mine, ref)
        last = rng.integers(0, 5, n)
        observations, *_ = env.step(last.tolist())
