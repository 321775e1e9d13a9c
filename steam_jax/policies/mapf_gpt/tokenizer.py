"""The MAPF-GPT observation tokenizer: 256 int32 tokens per agent, bit-exact with the official one.

Vocabulary (67 ids): 0..40 the integers -20..20 (id = v + 20); 41 = -80 (obstacle / unreachable);
42 = -40 (cost difference < -20); 43 = +40 (difference > +20); 44..49 = history ``n w u d l r``;
50..65 = greedy bits ``50 + 8*up + 4*down + 2*left + right``; 66 = ``!`` padding.

Layout of one observation:

* ``[0:121]``   11x11 cost-to-go window around the agent (radius 5), row-major, row offset -5..5
  outer, column offset -5..5 inner: 41 if the cell is an obstacle / unreachable / off the map, else
  ``v = D(cell) - D(agent cell)`` encoded as 43 if v > 20, 42 if v < -20, else v + 20.
* ``[121:251]`` 13 agent slots of 10 tokens ``drow, dcol, gdrow, gdcol, h1..h5 (oldest first),
  greedy``; empty slots are all 66. ``drow, dcol = other_pos - my_pos``; ``gdrow, gdcol =
  clamp(other_goal - my_pos, -20, 20)``; ``greedy`` uses the slot agent's own field: bit 1 iff that
  neighbour cell is reachable and strictly cheaper than the agent's cell.
* ``[251:256]`` 66 x 5.

Neighbour selection (``variant``):

* ``'inference'`` (official HEAD inference): every shown agent whose cell lies in the 11x11 square,
  ordered by (Manhattan distance, agent index), the first 13 (self is slot 0).
* ``'training'`` (the official imitation-data generator): square filter, then order by (BFS distance
  from my cell to theirs, index), agents unreachable from my cell excluded, the first 13. The pair
  distances come from a unit BFS from every agent's cell (``cost2go.distance_fields`` on the
  positions; the grid is undirected so ``d(i, j) = d(j, i)``). Note the generator also feeds
  *executed* moves as history and a ``w`` quirk at the final step: that is the caller's ``history``.

Off-map cells: pogema pads the map with a ring of obstacles and, beyond it, free cells that no goal
on the map can reach, so every padded cell is an obstacle or unreachable (token 41, greedy bit 0).
Treating off-map cells as unreachable (+inf) therefore yields the same tokens from the *unpadded*
map, and relative coordinates do not depend on the padding offset (tested against pogema's
``global_obstacles``). Bottom/right obstacle padding used to batch maps of different sizes changes
nothing either.

Non-integer (weighted) fields: ``v = round(D(cell) - D(agent cell))`` with round-half-to-even
(``jnp.round``, like Python's ``round``), then the +-20 clamp; the greedy bits compare the raw
float values. Unit fields are integers, so this is exact for them. If the agent's own cell is
unreachable (+inf), finite window cells encode as 42 (the official code subtracts its uint16
"unreachable" 65535 and clamps) and any finite neighbour sets a greedy bit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from steam_jax import cost2go
from steam_jax.types import MOVES, Array

OBS_RADIUS = 5
WINDOW = 2 * OBS_RADIUS + 1
NUM_CELLS = WINDOW * WINDOW  # 121
MAX_AGENTS = 13
NUM_HISTORY = 5
SLOT = 4 + NUM_HISTORY + 1  # 10 tokens per agent slot
SEQ_LEN = 256
VALUE_LIMIT = 20

TOK_OBSTACLE = 41  # -80
TOK_BELOW = 42  # -40
TOK_ABOVE = 43  # +40
TOK_HIST_NONE = 44  # 'n'; 45..49 = w u d l r (= 45 + action id)
TOK_GREEDY0 = 50  # "0000"
TOK_PAD = 66  # '!'

VARIANTS = ("inference", "training")


def value_token(v):
    """Integer value in -20..20 -> its id (v + 20)."""
    return v + VALUE_LIMIT


def history_tokens(history: Array) -> Array:
    """(..., 5) actions (-1 = none) -> ids: -1 -> 44 ('n'), a in 0..4 -> 45 + a."""
    h = jnp.asarray(history, jnp.int32)
    return jnp.where(h < 0, TOK_HIST_NONE, TOK_HIST_NONE + 1 + jnp.clip(h, 0, 4)).astype(jnp.int32)


def _gather(fields: Array, obstacles: Array, rows: Array, cols: Array) -> Array:
    """fields[i, rows[i, ...], cols[i, ...]] with off-map and obstacle cells = +inf. (N, ...)."""
    h, w = obstacles.shape
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    r = jnp.clip(rows, 0, h - 1)
    c = jnp.clip(cols, 0, w - 1)
    n = fields.shape[0]
    idx = jnp.arange(n).reshape((n,) + (1,) * (rows.ndim - 1))
    vals = fields[idx, r, c]
    blocked = ~inside | obstacles[r, c]
    return jnp.where(blocked, jnp.inf, vals.astype(jnp.float32))


def cost2go_window_tokens(obstacles: Array, positions: Array, fields: Array) -> Array:
    """(N, 121) int32: the 11x11 cost-to-go window of every agent (its own field)."""
    off = jnp.arange(-OBS_RADIUS, OBS_RADIUS + 1, dtype=jnp.int32)
    rows = positions[:, 0, None, None] + off[None, :, None] + 0 * off[None, None, :]
    cols = positions[:, 1, None, None] + 0 * off[None, :, None] + off[None, None, :]
    win = _gather(fields, obstacles, rows, cols)  # (N, 11, 11)
    centre = win[:, OBS_RADIUS, OBS_RADIUS]
    blocked = ~jnp.isfinite(win)
    diff = jnp.where(blocked, 0.0, win - centre[:, None, None])  # -inf if the centre is unreachable
    v = jnp.clip(jnp.round(diff), -VALUE_LIMIT - 1, VALUE_LIMIT + 1).astype(jnp.int32)
    tok = jnp.where(v > VALUE_LIMIT, TOK_ABOVE, jnp.where(v < -VALUE_LIMIT, TOK_BELOW, value_token(v)))
    tok = jnp.where(blocked, TOK_OBSTACLE, tok)
    return tok.reshape(positions.shape[0], NUM_CELLS).astype(jnp.int32)


def greedy_tokens(obstacles: Array, positions: Array, fields: Array) -> Array:
    """(N,) int32: ``50 + 8*up + 4*down + 2*left + right``, bit = neighbour reachable and cheaper."""
    nbr = positions[:, None, :] + MOVES[None, 1:, :]  # (N, 4, 2) up, down, left, right
    val = _gather(fields, obstacles, nbr[..., 0], nbr[..., 1])
    cur = _gather(fields, obstacles, positions[:, None, 0], positions[:, None, 1])  # (N, 1)
    bits = (jnp.isfinite(val) & (val < cur)).astype(jnp.int32)
    return TOK_GREEDY0 + bits @ jnp.array([8, 4, 2, 1], jnp.int32)


def select_neighbours(obstacles: Array, positions: Array, active: Array, variant: str = "inference"):
    """Slot agents of every observer.

    Returns ``(idx (N, K) int32, valid (N, K) bool)`` with ``K = min(13, N)``: the agents shown in the
    first K slots, in slot order (self first).
    """
    n = positions.shape[0]
    d = positions[None, :, :] - positions[:, None, :]  # [i, j] = pos_j - pos_i
    in_view = jnp.all(jnp.abs(d) <= OBS_RADIUS, axis=-1) & active[None, :]
    if variant == "inference":
        dist = jnp.sum(jnp.abs(d), axis=-1).astype(jnp.float32)
    elif variant == "training":
        from_pos = cost2go.distance_fields(obstacles, positions)  # (N, H, W): BFS from each agent's cell
        # dist[i, j] = BFS(pos_j -> pos_i) = BFS(pos_i -> pos_j) on the undirected grid.
        dist = from_pos[:, positions[:, 0], positions[:, 1]].T
    else:
        raise ValueError(f"unknown tokenizer variant {variant!r}; expected one of {VARIANTS}")
    ok = in_view & jnp.isfinite(dist)
    key = jnp.where(ok, dist, jnp.inf)
    key = jnp.where(jnp.eye(n, dtype=bool), -1.0, key)  # self always occupies slot 0
    k = min(MAX_AGENTS, n)
    # Stable sort: equal distances keep index order, i.e. the (distance, index) order.
    order = jnp.argsort(key, axis=1, stable=True)[:, :k].astype(jnp.int32)
    valid = jnp.isfinite(jnp.take_along_axis(key, order, axis=1))
    return order, valid


def _tokenize(obstacles, positions, goals, fields, history, active, variant):
    n = positions.shape[0]
    obstacles = obstacles.astype(bool)
    positions = positions.astype(jnp.int32)
    goals = goals.astype(jnp.int32)
    fields = fields.astype(jnp.float32)
    active = jnp.ones((n,), bool) if active is None else active.astype(bool)

    cells = cost2go_window_tokens(obstacles, positions, fields)  # (N, 121)
    greedy = greedy_tokens(obstacles, positions, fields)  # (N,)
    hist = history_tokens(history)  # (N, 5)
    idx, valid = select_neighbours(obstacles, positions, active, variant)  # (N, K)

    me = positions[:, None, :]
    rel = positions[idx] - me  # (N, K, 2), within [-5, 5]
    rel_goal = jnp.clip(goals[idx] - me, -VALUE_LIMIT, VALUE_LIMIT)
    slots = jnp.concatenate(
        [value_token(rel), value_token(rel_goal), hist[idx], greedy[idx][..., None]], axis=-1
    )  # (N, K, 10)
    slots = jnp.where(valid[..., None], slots, TOK_PAD)
    k = idx.shape[1]
    if k < MAX_AGENTS:
        slots = jnp.concatenate([slots, jnp.full((n, MAX_AGENTS - k, SLOT), TOK_PAD, jnp.int32)], axis=1)
    tail = jnp.full((n, SEQ_LEN - NUM_CELLS - MAX_AGENTS * SLOT), TOK_PAD, jnp.int32)
    return jnp.concatenate([cells, slots.reshape(n, MAX_AGENTS * SLOT), tail], axis=1).astype(jnp.int32)


def validate_inputs(obstacles, positions, goals, fields, history, active=None, variant="inference",
                    batched: bool = False):
    """Host-side checks (shapes always; values when the arrays are concrete). Raises ValueError.

    ``batched=True`` expects one extra leading episode axis on every array.
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown tokenizer variant {variant!r}; expected one of {VARIANTS}")
    lead = 1 if batched else 0
    e = tuple(np.shape(positions)[:1]) if batched else ()
    if np.ndim(obstacles) != 2 + lead:
        raise ValueError(f"obstacles must be {'(E, ' if batched else '('}H, W), got shape {np.shape(obstacles)}")
    h, w = np.shape(obstacles)[lead:]
    if np.ndim(positions) != 2 + lead or np.shape(positions)[-1] != 2:
        raise ValueError(f"positions must be {'(E, ' if batched else '('}N, 2), got shape {np.shape(positions)}")
    n = np.shape(positions)[lead]
    if n < 1:
        raise ValueError("tokenize needs at least one agent")
    expect = {
        "obstacles": e + (h, w), "goals": e + (n, 2), "fields": e + (n, h, w),
        "history": e + (n, NUM_HISTORY), "active": e + (n,),
    }
    given = {"obstacles": obstacles, "goals": goals, "fields": fields, "history": history, "active": active}
    for name, arr in given.items():
        if arr is not None and tuple(np.shape(arr)) != expect[name]:
            raise ValueError(f"{name} must have shape {expect[name]} (N={n} agents, map {h}x{w}), "
                             f"got {tuple(np.shape(arr))}")
    if not jnp.issubdtype(jnp.result_type(fields), jnp.floating):
        raise ValueError(f"fields must be float (+inf = unreachable), got dtype {jnp.result_type(fields)}")
    arrays = (positions, goals, history) + (() if active is None else (active,))
    if any(isinstance(a, jax.core.Tracer) for a in arrays):
        return
    for name, a in (("positions", np.asarray(positions)), ("goals", np.asarray(goals))):
        if not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"{name} must be integer (row, col), got dtype {a.dtype}")
        out = (a[..., 0] < 0) | (a[..., 0] >= h) | (a[..., 1] < 0) | (a[..., 1] >= w)
        if out.any():
            i = tuple(int(x) for x in np.argwhere(out)[0])
            raise ValueError(f"{name}{list(i)} = {a[i].tolist()} lies outside the {h}x{w} map")
    hist = np.asarray(history)
    if not np.issubdtype(hist.dtype, np.integer) or hist.min() < -1 or hist.max() > 4:
        raise ValueError(f"history must hold actions 0..4 or -1 (none), got values {np.unique(hist).tolist()}")


def tokenize(obstacles, positions, goals, fields, history, *, active=None, variant: str = "inference"):
    """MAPF-GPT observation tokens for every agent of ONE episode (vmap for more).

    Args:
      obstacles: (H, W) bool, True = obstacle, the unpadded map (or one padded bottom/right with
        obstacles); cells outside behave as obstacles.
      positions: (N, 2) int32 (row, col).
      goals: (N, 2) int32 (row, col).
      fields: (N, H, W) float32 cost-to-go of each agent to its own goal, +inf = unreachable (as
        ``cost2go`` returns them; weighted fields allowed, see the module doc for rounding).
      history: (N, 5) int32 past *chosen* actions oldest first, -1 = none ('n').
      active: optional (N,) bool; inactive agents are not shown to others (finish mode).
      variant: 'inference' (official HEAD) or 'training' (imitation-data generator), static.
    Returns:
      (N, 256) int32 token ids in 0..66.
    """
    validate_inputs(obstacles, positions, goals, fields, history, active, variant)
    return _tokenize_jit(jnp.asarray(obstacles), jnp.asarray(positions), jnp.asarray(goals),
                         jnp.asarray(fields), jnp.asarray(history),
                         None if active is None else jnp.asarray(active), variant)


_tokenize_jit = jax.jit(_tokenize, static_argnames=("variant",))


def tokenize_batch(obstacles, positions, goals, fields, history, *, active=None, variant="inference"):
    """``tokenize`` vmapped over a leading episode axis E, in one jitted call -> (E, N, 256) int32.

    Maps of different sizes are batched by padding them bottom/right with obstacles (fields +inf).
    """
    validate_inputs(obstacles, positions, goals, fields, history, active, variant, batched=True)
    return _tokenize_batch_jit(jnp.asarray(obstacles), jnp.asarray(positions), jnp.asarray(goals),
                               jnp.asarray(fields), jnp.asarray(history),
                               None if active is None else jnp.asarray(active), variant)


def _tokenize_batch(obstacles, positions, goals, fields, history, active, variant):
    if active is None:
        active = jnp.ones(positions.shape[:2], bool)
    return jax.vmap(lambda o, p, g, f, h, a: _tokenize(o, p, g, f, h, a, variant))(
        obstacles, positions, goals, fields, history, active)


_tokenize_batch_jit = jax.jit(_tokenize_batch, static_argnames=("variant",))
