"""Bridge to pogema 1.4.0 (host side; the JAX core never imports pogema).

* ``task_from_grid_config(gc)``: exactly the task pogema creates for a ``GridConfig`` (obstacles in
  unpadded coordinates, starts, goals; in restart mode the whole lifelong goal sequence).
* ``env_config_from_grid_config(gc)``: the matching ``env.EnvConfig``.
* ``make_pogema_env(gc)``: pogema's own env (with its metric wrappers) on a private copy of ``gc``.
* ``replay_in_pogema(gc, actions)``: step pogema with given actions, record everything per step.

Lifelong goals: pogema draws each new goal from a per-agent ``numpy`` generator
(``default_rng(s_i)``, ``s = default_rng(seed).integers(2**31 - 1, size=N)``), and the draw depends only
on that generator and the cell just reached (= the goal just reached). So the k-th goal of agent i
does not depend on the trajectory and can be precomputed: goals[:, 0] is the first goal, goals[:, k]
the goal after the k-th arrival. At most one arrival per step happens (a new goal is never the
current cell, except in pogema's '$'-map quirk below), so G = max_episode_steps + 1 always suffices.

Quirk reproduced for maps with '$' goal cells (``possible_targets_xy``): pogema compares unpadded
candidates with the *padded* current cell, so the "not the current cell" exclusion is really
"not current cell + (r, r)", and a new goal may equal the cell just reached (the agent then arrives
again on the next step it stays there).
"""

from __future__ import annotations

import copy
import warnings

import numpy as np

from steam_jax.env import EnvConfig
from steam_jax.types import Task


def _pogema():
    import pogema  # noqa: WPS433 (deliberately lazy)

    return pogema


def _private_config(grid_config):
    """A deep copy: pogema shuffles ``possible_*_xy`` lists of the config in place on reset."""
    if isinstance(grid_config, dict):
        grid_config = _pogema().GridConfig(**grid_config)
    return copy.deepcopy(grid_config)


def make_pogema_env(grid_config):
    """``pogema_v0`` on a private copy of ``grid_config``, already reset (first-reset task).

    Returns the env (wrapped with pogema's metric wrappers and time limit).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = _pogema().pogema_v0(grid_config=_private_config(grid_config))
        env.reset()
    return env


def env_config_from_grid_config(grid_config) -> EnvConfig:
    """The ``EnvConfig`` with the same collision system, on_target, time limit and radius."""
    return EnvConfig(collision_system=grid_config.collision_system, on_target=grid_config.on_target,
                     max_episode_steps=int(grid_config.max_episode_steps),
                     obs_radius=int(grid_config.obs_radius))


def _lifelong_goal_sequences(env, num_goals: int) -> np.ndarray:
    """(N, num_goals, 2) padded goal sequences, reproducing ``PogemaLifeLong._generate_new_target``."""
    u = env.unwrapped
    gc = u.grid_config
    grid = u.grid
    r = gc.obs_radius
    n = gc.num_agents
    rngs = copy.deepcopy(u.random_generators)  # fresh after reset; copies leave the env untouched
    first = [tuple(int(v) for v in g) for g in grid.finishes_xy]
    seqs = np.zeros((n, num_goals, 2), np.int64)
    if u.has_custom_sequences:
        tx = gc.targets_xy
        if not isinstance(tx[0][0], (list, tuple)):
            raise ValueError("pogema 1.4.0 restart mode with single targets_xy (letter maps) crashes on "
                             "the first arrival; give targets_xy as per-agent goal sequences")
        for i in range(n):
            seq = tx[i]
            for k in range(num_goals):
                seqs[i, k] = (seq[k % len(seq)][0] + r, seq[k % len(seq)][1] + r)
        seqs[:, 0] = first
        return seqs
    if gc.possible_targets_xy is not None:
        cand = np.asarray(gc.possible_targets_xy)  # shuffled in place by reset, as pogema uses it
        for i in range(n):
            rng, cur = rngs[i], first[i]
            seqs[i, 0] = cur
            for k in range(1, num_goals):
                # generate_from_possible_targets: choice(list, 1) draws like choice(array, 1)
                new = tuple(int(v) for v in rng.choice(cand, 1)[0])
                while new == cur:  # cur is padded, candidates are not (pogema quirk)
                    new = tuple(int(v) for v in rng.choice(cand, 1)[0])
                cur = (new[0] + r, new[1] + r)
                seqs[i, k] = cur
        return seqs
    comp_arrays = {}
    for i in range(n):
        rng, cur = rngs[i], first[i]
        seqs[i, 0] = cur
        for k in range(1, num_goals):
            cid = grid.point_to_component[cur]
            if cid not in comp_arrays:
                comp_arrays[cid] = np.asarray(grid.component_to_points[cid])
            comp = comp_arrays[cid]
            if len(comp) < 2:
                raise ValueError(f"agent {i}: goal component has a single cell; pogema would loop forever")
            new = tuple(int(v) for v in rng.choice(comp, 1)[0])  # generate_new_target
            while new == cur:
                new = tuple(int(v) for v in rng.choice(comp, 1)[0])
            cur = new
            seqs[i, k] = cur
    return seqs


def task_from_env(env, num_goals: int | None = None) -> Task:
    """The ``Task`` of an already reset pogema env (see ``task_from_grid_config``)."""
    u = env.unwrapped
    gc = u.grid_config
    r = gc.obs_radius
    obst = np.asarray(u.grid.obstacles)[r:-r, r:-r] != 0
    starts = np.asarray(u.grid.positions_xy, np.int64) - r
    if gc.on_target == "restart":
        g = int(gc.max_episode_steps) + 1 if num_goals is None else int(num_goals)
        goals = _lifelong_goal_sequences(env, g) - r
    else:
        goals = (np.asarray(u.grid.finishes_xy, np.int64) - r)[:, None, :]
    return Task(obstacles=obst, starts=starts.astype(np.int32), goals=goals.astype(np.int32),
                map_shape=np.asarray(obst.shape, np.int32))


def task_from_grid_config(grid_config, num_goals: int | None = None) -> Task:
    """Exactly the task pogema 1.4.0 creates for ``grid_config`` on its first reset.

    Args:
      grid_config: ``pogema.GridConfig`` (or dict of its fields). It is not modified.
      num_goals: restart mode only: G, the number of goals per agent (default max_episode_steps + 1).
    Returns:
      ``Task`` with numpy arrays: obstacles (H, W) bool (unpadded), starts (N, 2) int32,
      goals (N, G, 2) int32 (G = 1 unless on_target == 'restart'), map_shape (2,) int32.
    """
    return task_from_env(make_pogema_env(grid_config), num_goals)


def replay_in_pogema(grid_config, actions_TN) -> dict:
    """Run pogema on ``grid_config`` with the given actions until it is done (or actions run out).

    Args:
      grid_config: ``pogema.GridConfig``; not modified.
      actions_TN: (T, N) ints; row t is sent (as a fresh list) at step t.
    Returns:
      dict with, for the S steps actually taken (S <= T):
        positions (S + 1, N, 2) int32 unpadded (row 0 = after reset), goals (S + 1, N, 2),
        active (S + 1, N) bool, terminated (S, N) bool, truncated (S, N) bool, rewards (S, N),
        num_steps S, done (bool), metrics (pogema's final infos[0]['metrics'], {} if not done).
    """
    env = make_pogema_env(grid_config)
    u = env.unwrapped
    r = u.grid_config.obs_radius
    n = u.grid_config.num_agents
    actions = np.asarray(actions_TN)

    def snap():
        return (np.asarray(u.grid.positions_xy, np.int32) - r, np.asarray(u.grid.finishes_xy, np.int32) - r,
                np.array([u.grid.is_active[i] for i in range(n)], bool))

    pos, goals, act = [], [], []
    term, trunc, rew = [], [], []
    p, g, a = snap()
    pos.append(p), goals.append(g), act.append(a)
    metrics, done = {}, False
    for t in range(actions.shape[0]):
        _, rw, te, tr, infos = env.step([int(x) for x in actions[t]])
        p, g, a = snap()
        pos.append(p), goals.append(g), act.append(a)
        term.append(np.asarray(te, bool)), trunc.append(np.asarray(tr, bool)), rew.append(np.asarray(rw))
        if all(te) or all(tr):
            done = True
            metrics = dict(infos[0].get("metrics", {}))
            break
    s = len(term)
    return {
        "positions": np.stack(pos), "goals": np.stack(goals), "active": np.stack(act),
        "terminated": np.stack(term) if s else np.zeros((0, n), bool),
        "truncated": np.stack(trunc) if s else np.zeros((0, n), bool),
        "rewards": np.stack(rew) if s else np.zeros((0, n)),
        "num_steps": s, "done": done, "metrics": metrics,
    }
