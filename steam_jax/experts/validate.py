"""Plan checks: a pure-numpy MAPF validator and a replay in the JAX environment.

* :func:`validate_solution` checks a plan against the classical MAPF rules (4-connected moves or
  waits, free cells only, no vertex conflicts, no swap conflicts, starts and goals match) and raises
  :class:`InvalidPlanError` (a ``ValueError``) naming the first violation.
* :func:`plan_to_actions` turns a plan into POGEMA actions (0 wait, 1 up, 2 down, 3 left, 4 right).
* :func:`replay_in_env` steps ``steam_jax.env`` (soft collisions, ``on_target='nothing'``) with those
  actions and checks that no move is ever blocked and that every agent ends on its goal. The env is
  imported lazily, so this module works without JAX being initialised.
* :func:`checked_solve` is ``solve`` followed by both checks (the expert step of every imitation
  dataset); :func:`plan_outcome` names how such a call ended, as the datasets count it.
"""

from __future__ import annotations

import functools

import numpy as np

# (d_row, d_col) -> action id, POGEMA's MOVES
_MOVE_TO_ACTION = {(0, 0): 0, (-1, 0): 1, (1, 0): 2, (0, -1): 3, (0, 1): 4}


class InvalidPlanError(ValueError):
    """A plan breaks a MAPF rule; the message names the step, the agents and the cells."""


def validate_solution(obstacles, starts, goals, paths) -> None:
    """Raise :class:`InvalidPlanError` unless ``paths`` is a valid MAPF plan.

    Args:
      obstacles: (H, W) bool, True = obstacle.
      starts, goals: (N, 2) int (row, col).
      paths: (T + 1, N, 2) int (row, col), ``T >= 0``.
    Returns:
      None when the plan is valid.
    """
    obstacles = np.asarray(obstacles, dtype=bool)
    starts = np.asarray(starts)
    goals = np.asarray(goals)
    paths = np.asarray(paths)
    h, w = obstacles.shape
    n = starts.shape[0]
    if paths.ndim != 3 or paths.shape[1:] != (n, 2) or paths.shape[0] < 1:
        raise InvalidPlanError(f"paths must have shape (T + 1, {n}, 2), got {paths.shape}")
    if not np.issubdtype(paths.dtype, np.integer):
        raise InvalidPlanError(f"paths must be integer cells, got dtype {paths.dtype}")
    bad = np.nonzero(np.any(paths[0] != starts, axis=-1))[0]
    if bad.size:
        a = int(bad[0])
        raise InvalidPlanError(f"agent {a} starts at {tuple(paths[0, a].tolist())}, expected {tuple(starts[a].tolist())}")
    bad = np.nonzero(np.any(paths[-1] != goals, axis=-1))[0]
    if bad.size:
        a = int(bad[0])
        raise InvalidPlanError(f"agent {a} ends at {tuple(paths[-1, a].tolist())}, not on its goal {tuple(goals[a].tolist())}")
    r, c = paths[..., 0], paths[..., 1]
    outside = (r < 0) | (r >= h) | (c < 0) | (c >= w)
    if outside.any():
        t, a = (int(x[0]) for x in np.nonzero(outside))
        raise InvalidPlanError(f"step {t}: agent {a} at {tuple(paths[t, a].tolist())} is outside the {h}x{w} grid")
    on_obs = obstacles[r, c]
    if on_obs.any():
        t, a = (int(x[0]) for x in np.nonzero(on_obs))
        raise InvalidPlanError(f"step {t}: agent {a} is on the obstacle {tuple(paths[t, a].tolist())}")
    step = np.abs(np.diff(paths, axis=0)).sum(-1)  # (T, N) Manhattan length of each move
    if (step > 1).any():
        t, a = (int(x[0]) for x in np.nonzero(step > 1))
        raise InvalidPlanError(
            f"step {t}->{t + 1}: agent {a} jumps {tuple(paths[t, a].tolist())} -> {tuple(paths[t + 1, a].tolist())} "
            "(not a wait or a 4-neighbour move)"
        )
    flat = r.astype(np.int64) * w + c  # (T + 1, N)
    for t in range(flat.shape[0]):
        row = flat[t]
        uniq, counts = np.unique(row, return_counts=True)
        if (counts > 1).any():
            cell = int(uniq[np.argmax(counts > 1)])
            ag = np.nonzero(row == cell)[0].tolist()
            raise InvalidPlanError(f"step {t}: vertex conflict of agents {ag} at {(cell // w, cell % w)}")
        if t == 0:
            continue
        prev = flat[t - 1]
        # swap: a goes u->v while b goes v->u (u != v)
        where_prev = {int(v): i for i, v in enumerate(prev)}
        for a in range(n):
            if prev[a] == row[a]:
                continue
            b = where_prev.get(int(row[a]))
            if b is not None and b != a and row[b] == prev[a]:
                raise InvalidPlanError(
                    f"step {t - 1}->{t}: swap conflict of agents {a} and {b} on the edge "
                    f"{tuple(paths[t - 1, a].tolist())} <-> {tuple(paths[t - 1, b].tolist())}"
                )
    return None


def plan_to_actions(paths) -> np.ndarray:
    """Per-step POGEMA actions of a plan.

    Args:
      paths: (T + 1, N, 2) int (row, col), consecutive rows differing by a wait or a unit move.
    Returns:
      (T, N) int32 actions: 0 wait, 1 up, 2 down, 3 left, 4 right (row grows downward).
    """
    paths = np.asarray(paths)
    d = np.diff(paths, axis=0).astype(np.int64)  # (T, N, 2)
    code = (d[..., 0] + 1) * 3 + (d[..., 1] + 1)
    table = np.full(9, -1, np.int32)
    for (dr, dc), act in _MOVE_TO_ACTION.items():
        table[(dr + 1) * 3 + (dc + 1)] = act
    ok = (np.abs(d) <= 1).all(-1)
    acts = np.where(ok, table[np.clip(code, 0, 8)], -1)
    if (acts < 0).any():
        t, a = (int(x[0]) for x in np.nonzero(acts < 0))
        raise InvalidPlanError(f"step {t}->{t + 1}: agent {a} makes no single move {tuple(d[t, a].tolist())}")
    return acts.astype(np.int32)


@functools.lru_cache(maxsize=1)
def _jitted_scan():
    import jax

    from steam_jax import env as env_mod

    return jax.jit(env_mod.scan_actions, static_argnums=0)  # config is static and hashable


def replay_in_env(obstacles, starts, goals, paths) -> dict:
    """Replay a plan in ``steam_jax.env`` (soft collisions, on_target='nothing') and check it.

    Every planned move must happen (``StepInfo.blocked`` never True, positions equal the plan after
    every step) and every agent must end on its goal.

    Args:
      obstacles: (H, W) bool; starts, goals: (N, 2) int; paths: (T + 1, N, 2) int.
    Returns:
      ``{"steps": T, "positions": (N, 2) final positions}``.
    Raises:
      InvalidPlanError: a move was blocked, the env diverged from the plan, or an agent is not on its
        goal at the end.
    """
    import jax.numpy as jnp

    from steam_jax import env as env_mod
    from steam_jax.types import Task

    obstacles = np.asarray(obstacles, dtype=bool)
    starts = np.asarray(starts, np.int32)
    goals = np.asarray(goals, np.int32)
    paths = np.asarray(paths, np.int32)
    actions = plan_to_actions(paths)
    t_len = actions.shape[0]
    # pad with waits to a multiple of 64 steps so that plans of similar length share one compile
    t_pad = max(64, -(-t_len // 64) * 64)
    config = env_mod.EnvConfig(collision_system="soft", on_target="nothing", max_episode_steps=t_pad + 1)
    task = Task(
        obstacles=jnp.asarray(obstacles),
        starts=jnp.asarray(starts),
        goals=jnp.asarray(goals[:, None, :]),
        map_shape=jnp.asarray(obstacles.shape, jnp.int32),
    )
    if t_len == 0:
        pos = np.asarray(env_mod.reset(config, task).positions)
    else:
        scan = _jitted_scan()
        padded = np.zeros((t_pad, actions.shape[1]), np.int32)
        padded[:t_len] = actions
        _, traj = scan(config, task, jnp.asarray(padded))
        blocked = np.asarray(traj["blocked"])[:t_len]
        positions = np.asarray(traj["positions"])[:t_len]
        if blocked.any():
            t, a = (int(x[0]) for x in np.nonzero(blocked))
            raise InvalidPlanError(f"step {t}->{t + 1}: the env blocked agent {a}'s move (action {actions[t, a]})")
        diff = np.any(positions != paths[1:], axis=-1)
        if diff.any():
            t, a = (int(x[0]) for x in np.nonzero(diff))
            raise InvalidPlanError(
                f"step {t}->{t + 1}: env put agent {a} at {tuple(positions[t, a].tolist())}, plan says {tuple(paths[t + 1, a].tolist())}"
            )
        pos = positions[-1]
    off = np.any(pos != goals, axis=-1)
    if off.any():
        a = int(np.argmax(off))
        raise InvalidPlanError(f"after replay agent {a} is at {tuple(pos[a].tolist())}, not on its goal {tuple(goals[a].tolist())}")
    return {"steps": t_len, "positions": pos}


def checked_solve(obstacles, starts, goals, *, refine_iters: int = 0, pad_to: int | None = None, **solve_kw):
    """``solve`` (``refine_iters`` > 0: that many LNS iterations on LaCAM's first plan; 0: the first
    plan), then :func:`validate_solution` and :func:`replay_in_env` on the map padded with obstacles
    to ``pad_to x pad_to`` (no move changes; every map of a dataset then shares one compiled replay).

    Returns the ``Solution``. Raises ``NoSolutionError`` (no plan) or :class:`InvalidPlanError`.
    """
    from steam_jax.experts.lacam import solve
    from steam_jax.maps import pad_obstacles

    sol = solve(obstacles, starts, goals, refine=refine_iters > 0, refine_iters=refine_iters or None, **solve_kw)
    paths = np.asarray(sol.paths, np.int32)
    validate_solution(obstacles, starts, goals, paths)  # no vertex / swap conflicts, unit moves
    grid = np.asarray(obstacles, bool)
    replay_in_env(grid if pad_to is None else pad_obstacles(grid, (pad_to, pad_to)), starts, goals, paths)
    return sol


def plan_outcome(fn, *args, **kwargs):
    """``(fn(*args, **kwargs), "solved")``, or ``(None, "unsolved")`` when it raised ``NoSolutionError``
    and ``(None, "invalid")`` when it raised :class:`InvalidPlanError`: an expert call's outcome, as
    the imitation datasets count it."""
    from steam_jax.experts.lacam import NoSolutionError

    try:
        return fn(*args, **kwargs), "solved"
    except NoSolutionError:
        return None, "unsolved"
    except InvalidPlanError:
        return None, "invalid"
