"""The single-grid collision code of steam_jax.env (2026-12-16 speed-up) against references.

``env._move`` builds one small-integer H x W grid per step (obstacles, occupants) and the collision
rules scatter their claims onto it (soft: ``max`` of 2n + 2 - i; block_both: target counts). Checked:

* on random, very crowded single steps (maps down to 1 x W and H x 1, obstacles, inactive agents
  sharing cells, rotations, chains), ``moved`` / ``blocked`` / new positions equal those of the
  previous implementation (int32 occupancy + claim grids, verified against pogema on 3,000 episodes),
  kept below as the reference, for all three collision systems;
* with N = 126 / 127 / 130 agents, around the uint8 -> int16 switch of the grid dtype (2n + 2 must
  fit), the same, and step-for-step parity with pogema 1.4.0 at N = 130 (int16 grid), which the main
  parity suite (N <= 48) does not reach.
"""

from __future__ import annotations

import warnings
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from steam_jax import env as E
from steam_jax.types import MOVES, Task

warnings.filterwarnings("ignore")


# ---------------------------------------------------------------- reference: the int32 two-grid code

def _occupants(p_flat, active, hw):
    """n, the agent ids and each cell's active occupant (n where none)."""
    n = p_flat.shape[0]
    idx = jnp.arange(n, dtype=jnp.int32)
    return n, idx, jnp.full((hw,), n, jnp.int32).at[jnp.where(active, p_flat, hw)].set(idx, mode="drop")


def _ref_priority(free_t, t_flat, p_flat, active, is_move, hw):
    n, idx, occ = _occupants(p_flat, active, hw)
    base = active & is_move & free_t
    k = occ[t_flat]
    kk = jnp.minimum(k, n - 1)
    k_after = (k < n) & (k > idx)
    k_before = (k < n) & (k < idx)

    def resolve(m):
        claim = jnp.full((hw,), n, jnp.int32).at[jnp.where(m, t_flat, hw)].min(idx, mode="drop")
        return base & ~(claim[t_flat] < idx) & ~k_after & ~(k_before & ~m[kk])

    def body(c):
        m, _, r = c
        new = resolve(m)
        return new, jnp.any(new != m), r + 1

    return lax.while_loop(lambda c: c[1] & (c[2] <= n), body, (base, jnp.bool_(True), jnp.int32(0)))[0]


def _ref_block_both(free_t, t_flat, p_flat, active, is_move, hw):
    occ = jnp.zeros((hw,), bool).at[jnp.where(active, p_flat, hw)].set(True, mode="drop")
    cnt = jnp.zeros((hw,), jnp.int32).at[jnp.where(active & free_t, t_flat, hw)].add(1, mode="drop")
    return active & free_t & ~occ[t_flat] & (cnt[t_flat] == 1)


def _ref_soft(free_t, t_flat, p_flat, active, is_move, hw):
    n, idx, occ = _occupants(p_flat, active, hw)
    mover0 = active & is_move & free_t
    j = occ[t_flat]
    has_j = mover0 & (j < n)
    jj = jnp.minimum(j, n - 1)
    mover = mover0 & ~(has_j & mover0[jj] & (t_flat[jj] == p_flat))
    claim = jnp.full((hw,), n, jnp.int32).at[jnp.where(mover, t_flat, hw)].min(idx, mode="drop")
    mover = mover & (claim[t_flat] == idx)

    def body(c):
        m, _, k = c
        new = m & ~(has_j & ~m[jj])
        return new, jnp.any(new != m), k + 1

    return lax.while_loop(lambda c: c[1] & (c[2] < n), body, (mover, jnp.bool_(True), jnp.int32(0)))[0]


_REF = {"soft": _ref_soft, "priority": _ref_priority, "block_both": _ref_block_both}


def _ref_move(cs, state, a):
    h, w = state.obstacles.shape
    pos = state.positions
    tgt = pos + MOVES[a]
    inb = (tgt[:, 0] >= 0) & (tgt[:, 0] < h) & (tgt[:, 1] >= 0) & (tgt[:, 1] < w)
    tr, tc = jnp.clip(tgt[:, 0], 0, h - 1), jnp.clip(tgt[:, 1], 0, w - 1)
    free_t = inb & ~state.obstacles[tr, tc]
    p_flat = pos[:, 0] * w + pos[:, 1]
    t_flat = jnp.where(free_t, tr * w + tc, p_flat)
    moved = _REF[cs](free_t, t_flat, p_flat, state.active, a != 0, h * w) & (a != 0)
    blocked = state.active & (a != 0) & free_t & ~moved
    return jnp.where(moved[:, None], tgt, pos), moved, blocked


# ---------------------------------------------------------------- random crowded single steps

def _random_states(rng, count, h, w, n, density):
    """``count`` states: active agents on distinct free cells, inactive ones anywhere free (they may
    share a cell with an active agent or each other, as after on_target='finish')."""
    obst, pos, act = [], [], []
    while len(obst) < count:
        ob = rng.random((h, w)) < density
        free = np.argwhere(~ob)
        n_act = int(rng.integers(1, n + 1))
        if len(free) < n_act:
            continue
        act_cells = free[rng.permutation(len(free))[:n_act]]
        other = free[rng.integers(0, len(free), size=n - n_act)]
        cells = np.concatenate([act_cells, other])
        order = rng.permutation(n)
        obst.append(ob)
        pos.append(cells[order])
        act.append((np.arange(n) < n_act)[order])
    obst, pos, act = np.stack(obst), np.stack(pos).astype(np.int32), np.stack(act)
    tasks = Task(obstacles=obst, starts=pos, goals=np.zeros((count, n, 1, 2), np.int32),
                 map_shape=np.tile(np.asarray([h, w], np.int32), (count, 1)))
    return tasks, act


@partial(jax.jit, static_argnums=(0, 1))
def _both_moves(cs, cfg, tasks, active, actions):
    def one(task, act, a):
        st = E.reset(cfg, task).replace(active=act)
        (new_r, new_c), moved, blocked = E._move(cfg, st, a)
        return (jnp.stack([new_r, new_c], axis=-1), moved, blocked), _ref_move(cs, st, a)

    return jax.vmap(one)(tasks, active, actions)


def _check_against_reference(cs, rng, count, h, w, n, density):
    tasks, active = _random_states(rng, count, h, w, n, density)
    # mostly moves (more conflicts), some waits
    actions = np.where(rng.random((count, n)) < 0.15, 0, rng.integers(1, 5, size=(count, n))).astype(np.int32)
    cfg = E.EnvConfig(collision_system=cs)
    new, ref = _both_moves(cs, cfg, tasks, active, actions)
    for name, a, b in zip(("positions", "moved", "blocked"), new, ref):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f"{cs} {h}x{w} N={n}: {name}")
    return np.asarray(ref[1]), np.asarray(ref[2])


@pytest.mark.parametrize("cs", E.COLLISION_SYSTEMS)
@pytest.mark.parametrize("h,w,n,density", [(1, 9, 6, 0.0), (8, 1, 5, 0.1), (6, 7, 30, 0.15), (9, 9, 60, 0.1)])
def test_single_grid_matches_int32_reference(cs, h, w, n, density):
    rng = np.random.default_rng([E.COLLISION_SYSTEMS.index(cs), h, w, n])
    moved, blocked = _check_against_reference(cs, rng, 400, h, w, n, density)
    assert moved.any() and blocked.any()  # both outcomes occur, so the comparison is not vacuous


@pytest.mark.parametrize("cs", E.COLLISION_SYSTEMS)
@pytest.mark.parametrize("n", [126, 127, 130])
def test_grid_dtype_switch_matches_reference(cs, n):
    # 2n + 2 <= 255 keeps uint8 (n <= 126); n >= 127 needs int16
    assert E._index_dtype(2 * n + 2) == (jnp.uint8 if n <= 126 else jnp.int16)
    rng = np.random.default_rng([n, E.COLLISION_SYSTEMS.index(cs)])
    moved, blocked = _check_against_reference(cs, rng, 24, 13, 12, n, 0.05)
    assert moved.any() and blocked.any()


@pytest.mark.parametrize("cs", E.COLLISION_SYSTEMS)
def test_pogema_parity_with_int16_grid(cs):
    """130 agents (int16 grid) step for step against pogema 1.4.0, every on_target mode once."""
    pytest.importorskip("pogema")
    from pogema import GridConfig

    from steam_jax import pogema_bridge as B

    ot = E.ON_TARGET_MODES[E.COLLISION_SYSTEMS.index(cs)]
    t_steps = 16
    gc = GridConfig(size=20, density=0.15, num_agents=130, seed=7 + E.COLLISION_SYSTEMS.index(cs),
                    collision_system=cs, on_target=ot, max_episode_steps=t_steps, obs_radius=2)
    task = B.task_from_grid_config(gc)
    cfg = B.env_config_from_grid_config(gc)
    actions = np.random.default_rng(3).integers(1, 5, size=(t_steps, 130)).astype(np.int32)
    _, traj = jax.jit(E.scan_actions, static_argnums=0)(cfg, task, actions)
    ref = B.replay_in_pogema(gc, actions)
    s = ref["num_steps"]
    assert s == t_steps
    for key in ("positions", "goals", "active"):
        np.testing.assert_array_equal(np.asarray(traj[key][:s]), ref[key][1:], err_msg=f"{cs}/{ot}: {key}")
    assert np.asarray(traj["moved"]).any() and np.asarray(traj["blocked"]).any()
