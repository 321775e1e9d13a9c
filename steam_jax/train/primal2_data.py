"""Imitation data for PRIMAL2: PRIMAL2-style instances -> LaCAM expert -> replay check -> compact plans.

Unlike the MAPF-GPT data (``steam_jax.train.data``), a PRIMAL2 shard stores no observations: it stores
each episode's *plan* (map, starts, goals, executed actions). The trainer replays the actions in JAX
and computes every observation with ``steam_jax.policies.primal2`` at training time, so the observer
is the single source of truth and a dataset of a million agent-steps is a few megabytes.

Episode ``j`` of a dataset (all choices from ``numpy.random.default_rng([map_seed_offset, j])``):

1. Map. With probability ``warehouse_fraction`` a warehouse (``maps.warehouse_map`` with random shelf
   layout, starts/goals on its ``@``/``$`` cells as in the benchmark); otherwise a PRIMAL2 maze as
   PRIMAL2 trains on (Damani et al. 2021, github.com/marmotlab/PRIMAL2): world size
   ``w ~ U{world_min..world_max}``, density parameter ``d ~ U(density_min, density_max)``, wall
   components ``~ U{walls_min..walls_max}``. The maze is
   PRIMAL2's ``maze_generator`` (``maps.primal2_maze_map``) without its one-cell obstacle ring: side
   ``2 * (w // 2) + 1``. The ring changes no observation (out-of-map cells read as obstacles, hold
   no agent and no distance) and costs ~10 % more cells per map.
2. Agents. ``num_agents`` is drawn uniformly from the entries of ``agents`` that fit the map: at most
   ``max_agent_fraction`` of its free cells and within ``tasks.task_capacity``. Maps that fit none
   are skipped (counted). Task: ``tasks.sample_task`` with a key derived from the episode seed.
3. Expert. ``experts.solve`` (LaCAM, then ``refine_iters`` LNS iterations: an iteration cap, so the
   plan depends on the seed only, given enough ``time_limit``). ``NoSolutionError`` -> skipped and
   counted. The plan is checked by ``experts.validate_solution`` and replayed in ``steam_jax.env``
   (soft collisions, on_target 'nothing') by ``experts.replay_in_env``: every move happens and every
   agent ends on its goal, so the stored actions reproduce the plan exactly in the env.
4. Shards. ``shard_NNNNN.npz`` (``np.savez_compressed``, written atomically, complete or absent),
   one entry per solved episode, ragged arrays with offsets:

   ========================  ===============  =====================================================
   key                       shape / dtype    content
   ========================  ===============  =====================================================
   ``obstacles``             (E, P, P) bool   map, padded bottom/right with obstacles to ``pad_to``
   ``map_shape``             (E, 2) int32     unpadded (H, W)
   ``num_agents``            (E,) int32       N_e
   ``lengths``               (E,) int32       T_e, the plan's makespan (steps)
   ``agent_offsets``         (E + 1,) int64   episode e's agents are rows ``[o[e], o[e+1])``
   ``starts``, ``goals``     (A, 2) int16     (row, col)
   ``action_offsets``        (E + 1,) int64   episode e's actions are ``[o[e], o[e+1])``
   ``actions``               (sum T_e N_e,)   int8 POGEMA actions (0 wait, 1 up, 2 down, 3 left,
                                              4 right), row-major ``(T_e, N_e)``: they drive the replay
   ``stats``                 () str           JSON: per-shard counts and per-episode metadata
   ========================  ===============  =====================================================

   Labels are the executed actions (the expert's). An on-policy (DAgger-style) dataset would add a
   ``labels`` array in the layout of ``actions``: ``actions`` (the policy's moves) drive the replay and
   ``labels`` (the expert's choice in each visited state) are the targets; ``load_episodes`` and the
   trainer already take ``labels`` when a shard has them. See docs/primal2.md "Training".
5. ``manifest.json`` (rewritten after every shard) lists the shards; generation is resumable (rerun
   the same command: complete shards are kept), parallel over shards, and stops once the dataset
   holds ``budget`` agent-steps (sum of ``T_e * N_e``). Shards, manifest and workers are
   ``train.shards``' (shared with the MAPF-GPT data); a shard's agent-steps are its ``num_samples``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from steam_jax._checks import check_at_least, check_range, check_span, counts
from steam_jax.train import shards

FORMAT = "steam_jax.primal2_data"
VERSION = 1
MANIFEST = shards.MANIFEST


@dataclasses.dataclass(frozen=True)
class Primal2DataConfig(shards.ExpertConfig, time_limit=20.0, pad_to=61):
    """What a PRIMAL2 imitation dataset is made of (stored in the manifest; a resumed run must match).

    Attributes (beyond ``shards.ExpertConfig``'s time_limit, expert_seed and pad_to: expert seconds
    per instance, LaCAM + refinement; pad_to >= the largest side, 61 for world 60):
      episodes_per_shard: episode *seeds* per shard (unsolved or skipped ones leave gaps).
      world_min, world_max: PRIMAL2 world size range (inclusive); the maze interior side is
        ``2 * (w // 2) + 1``. PRIMAL2 trains on 10..60.
      density_min, density_max: PRIMAL2 obstacle-density parameter range; PRIMAL2 trains on U(0, 0.75).
      walls_min, walls_max: wall-component range (inclusive); PRIMAL2 draws 1..21.
      warehouse_fraction: probability that an episode is on a warehouse map instead of a maze.
      agents: the agent counts an episode may have (the trainer's lanes group episodes by count).
      max_agent_fraction: at most this share of the map's free cells is occupied by agents.
      map_seed_offset: episode ``j`` uses seeds from ``[map_seed_offset, j]``; use disjoint offsets for
        training and validation sets (the closed-loop validation of the trainer uses its own).
      refine_iters: LNS iterations after LaCAM's first plan (0 = LaCAM's first plan, which is often
        far from optimal in dense mazes: 58 % above the lower bound vs 18 % after 100 iterations on a
        41x41 maze with 64 agents).
    """

    episodes_per_shard: int = 16
    world_min: int = 10
    world_max: int = 60
    density_min: float = 0.0
    density_max: float = 0.75
    walls_min: int = 1
    walls_max: int = 21
    warehouse_fraction: float = 0.1
    agents: tuple = (8, 16, 32, 64)
    max_agent_fraction: float = 0.15
    map_seed_offset: int = 0
    refine_iters: int = 100

    def __post_init__(self):
        super().__post_init__()
        counts(self, "agents", distinct_sorted=True)
        check_at_least(self, 1, ("episodes_per_shard",))
        check_span(self, "world_min", "world_max", 2)
        check_span(self, "density_min", "density_max", 0.0, 1.0)
        check_span(self, "walls_min", "walls_max", 1)
        check_range(self, "warehouse_fraction", 0.0, 1.0)
        check_range(self, "max_agent_fraction", 0.0, 0.5, low_open=True)
        check_at_least(self, 0, ("map_seed_offset", "refine_iters"))
        side = 2 * (self.world_max // 2) + 1
        if self.warehouse_fraction > 0:
            side = max(side, WAREHOUSE_MAX_SIDE)
        if self.pad_to < side:
            raise ValueError(f"Primal2DataConfig: pad_to={self.pad_to} is smaller than the largest map side ({side})")


# ----------------------------------------------------------------------------- instances

#: training mazes draw their generator seed from [2**21, 2**32): the evaluation protocols and the
#: trainer's closed-loop validation use seeds below that (1000.., 1_000_000..).
TRAIN_MAP_SEED_MIN = 2**21
WAREHOUSE_MAX_SIDE = 42  # the largest warehouse side the sampler below can draw (checked in the tests)


def maze_interior(seed: int, world: int, density: float, walls: int) -> np.ndarray:
    """PRIMAL2's maze (``maps.primal2_maze_map``, the exact port) for world size ``world`` without its
    obstacle ring: (S, S) bool, S = 2 (w // 2) + 1. Not reduced to one component (PRIMAL2 trains on
    unchecked maps; ``tasks.sample_task`` keeps each goal in its start's component)."""
    from steam_jax import maps

    text = maps.primal2_maze_map(int(seed), env_size=int(world), wall_components=int(walls),
                                 obstacle_density=float(density), connected=False, border=False)
    return maps.parse_map(text).obstacles


def _warehouse_spec(rng: np.random.Generator):
    from steam_jax import maps

    params = dict(shelf_rows=int(rng.integers(2, 7)), shelves_per_row=int(rng.integers(1, 4)),
                  shelf_width=int(rng.integers(3, 9)), shelf_height=1, shelf_gap=int(rng.integers(1, 3)),
                  aisle_height=int(rng.integers(1, 3)), start_columns=int(rng.integers(1, 3)), start_width=2)
    return maps.parse_map(maps.warehouse_map(**params)), params


def episode_instance(cfg: Primal2DataConfig, j: int):
    """Instance of episode ``j``: ``(meta dict, obstacles (H, W) bool, starts (N, 2), goals (N, 2))``, or
    ``(meta, None, None, None)`` when no agent count of ``cfg.agents`` fits the map (``meta['skip']``)."""
    import jax

    from steam_jax import tasks

    seed = [int(cfg.map_seed_offset), int(j)]
    rng = np.random.default_rng(seed)
    if rng.random() < cfg.warehouse_fraction:
        spec, params = _warehouse_spec(rng)
        meta = {"kind": "warehouse", **params}
        obstacles = spec.obstacles
        target = spec
    else:
        world = int(rng.integers(cfg.world_min, cfg.world_max + 1))
        density = float(rng.uniform(cfg.density_min, cfg.density_max))
        walls = int(rng.integers(cfg.walls_min, cfg.walls_max + 1))
        map_seed = int(rng.integers(TRAIN_MAP_SEED_MIN, 2**32 - 1))  # never an evaluation / validation seed
        obstacles = maze_interior(map_seed, world, density, walls)
        meta = {"kind": "maze", "world": world, "density": round(density, 6), "walls": walls, "map_seed": map_seed}
        target = obstacles
    free = int((~obstacles).sum())
    cap = tasks.task_capacity(target)
    fits = [n for n in cfg.agents if n <= cfg.max_agent_fraction * free and n <= cap]
    meta.update({"episode": int(j), "shape": list(obstacles.shape), "free": free})
    if not fits:
        meta["skip"] = "no agent count fits"
        return meta, None, None, None
    n = int(fits[rng.integers(0, len(fits))])
    key = jax.random.PRNGKey(int(rng.integers(0, 2**31 - 1)))
    task = tasks.sample_task(key, target, n)
    meta["num_agents"] = n
    return meta, np.asarray(obstacles, bool), np.asarray(task.starts, np.int32), np.asarray(task.goals[:, 0], np.int32)


def solve_episode(cfg: Primal2DataConfig, obstacles, starts, goals):
    """Expert plan (LaCAM + LNS), validated and replayed in the JAX env -> ``(actions (T, N) int8, info)``.

    Raises ``experts.NoSolutionError`` / ``experts.InvalidPlanError`` (the caller counts them)."""
    from steam_jax import experts

    sol = experts.checked_solve(obstacles, starts, goals, time_limit=cfg.time_limit, seed=cfg.expert_seed,
                                refine_iters=cfg.refine_iters, pad_to=cfg.pad_to, portfolio=0)
    actions = experts.plan_to_actions(np.asarray(sol.paths, np.int32)).astype(np.int8)
    return actions, {"soc": int(sol.soc), "makespan": int(sol.makespan), "lower_bound": int(sol.lower_bound),
                     "solve_s": round(float(sol.runtime), 3)}


# ----------------------------------------------------------------------------- shards


def pack_episodes(episodes: Sequence[dict], pad_to: int) -> dict:
    """Episodes ``{obstacles (H, W), starts (N, 2), goals (N, 2), actions (T, N)[, labels (T, N)]}`` ->
    the shard arrays (see the module docstring). All or none of the episodes may carry ``labels``."""
    from steam_jax.maps import pad_obstacles

    e = len(episodes)
    with_labels = [("labels" in ep) for ep in episodes]
    if any(with_labels) and not all(with_labels):
        raise ValueError("pack_episodes: either every episode has labels or none has")
    obst = np.ones((e, pad_to, pad_to), bool)
    shapes = np.zeros((e, 2), np.int32)
    nums = np.zeros(e, np.int32)
    lens = np.zeros(e, np.int32)
    for i, ep in enumerate(episodes):
        o = np.asarray(ep["obstacles"], bool)
        obst[i] = pad_obstacles(o, (pad_to, pad_to))
        shapes[i] = o.shape
        a = np.asarray(ep["actions"])
        n = np.asarray(ep["starts"]).shape[0]
        if a.ndim != 2 or a.shape[1] != n or np.asarray(ep["goals"]).shape != (n, 2):
            raise ValueError(f"pack_episodes: episode {i} has starts {np.shape(ep['starts'])}, goals "
                             f"{np.shape(ep['goals'])}, actions {a.shape}; expected (N, 2), (N, 2), (T, N)")
        if a.size and (a.min() < 0 or a.max() > 4):
            raise ValueError(f"pack_episodes: episode {i} has actions outside 0..4")
        nums[i], lens[i] = n, a.shape[0]
    out = {
        "obstacles": obst, "map_shape": shapes, "num_agents": nums, "lengths": lens,
        "agent_offsets": np.r_[0, np.cumsum(nums)].astype(np.int64),
        "action_offsets": np.r_[0, np.cumsum(nums.astype(np.int64) * lens)].astype(np.int64),
        "starts": np.concatenate([np.asarray(ep["starts"]) for ep in episodes]).astype(np.int16) if e else np.zeros((0, 2), np.int16),
        "goals": np.concatenate([np.asarray(ep["goals"]) for ep in episodes]).astype(np.int16) if e else np.zeros((0, 2), np.int16),
        "actions": (np.concatenate([np.asarray(ep["actions"]).reshape(-1) for ep in episodes]).astype(np.int8)
                    if e else np.zeros(0, np.int8)),
    }
    if e and all(with_labels):
        out["labels"] = np.concatenate([np.asarray(ep["labels"]).reshape(-1) for ep in episodes]).astype(np.int8)
    return out


def write_shard(path, episodes: Sequence[dict], pad_to: int, stats: dict) -> Path:
    return shards.write_shard(path, stats, compress=True, **pack_episodes(episodes, pad_to))


def generate_shard(cfg: Primal2DataConfig, index: int, out_dir) -> dict:
    """Build shard ``index`` (episode seeds ``index * episodes_per_shard ...``), write it, return its stats."""
    from steam_jax.experts import plan_outcome

    t0 = time.time()
    episodes, metas = [], []
    stats = {"shard": index, "episodes": 0, "skipped": 0, "unsolved": 0, "invalid": 0, "num_samples": 0}
    for j in range(index * cfg.episodes_per_shard, (index + 1) * cfg.episodes_per_shard):
        meta, obstacles, starts, goals = episode_instance(cfg, j)
        if obstacles is None:
            stats["skipped"] += 1
            continue
        solved, outcome = plan_outcome(solve_episode, cfg, obstacles, starts, goals)
        if solved is None:
            stats[outcome] += 1
            continue
        actions, info = solved
        episodes.append({"obstacles": obstacles, "starts": starts, "goals": goals, "actions": actions})
        metas.append({**meta, **info})
        stats["episodes"] += 1
        stats["num_samples"] += int(actions.size)
    stats["seconds"] = round(time.time() - t0, 2)
    stats["episode_meta"] = metas
    write_shard(shards.shard_path(out_dir, index), episodes, cfg.pad_to, stats)
    return stats


KIND = shards.DatasetKind(
    format=FORMAT, version=VERSION, noun="PRIMAL2", command="data-primal2", config=Primal2DataConfig,
    build=generate_shard, totals=(("num_samples", "num_samples", 0), ("num_episodes", "episodes", 0),
                                  ("num_skipped", "skipped", 0), ("num_unsolved", "unsolved", 0),
                                  ("num_invalid", "invalid", 0)),
    entry=("episodes",), unit="agent-steps", progress=(("episodes", "episodes"), ("unsolved", "unsolved")))
read_shard_stats = shards.read_shard_stats


def read_manifest(data_dir) -> dict:
    return shards.read_manifest(KIND, data_dir)


def generate_dataset(out_dir, cfg: Primal2DataConfig = Primal2DataConfig(), *, budget: int, workers: int = 1,
                     max_shards: int | None = None, progress: bool = True) -> dict:
    """Generate shards until the dataset holds ``budget`` agent-steps (``shards.generate_dataset``:
    resumable, parallel over shards; a directory with another config is refused, naming the fields)."""
    return shards.generate_dataset(KIND, out_dir, cfg, budget=budget, workers=workers, max_shards=max_shards,
                                   progress=progress)


# ----------------------------------------------------------------------------- loading


@dataclasses.dataclass
class EpisodeSet:
    """All episodes of a dataset in memory (host numpy), ragged with offsets as in the shards.

    ``episode(e)`` returns one episode's unpacked arrays. ``labels`` is None for expert data (the
    labels are the actions)."""

    obstacles: np.ndarray
    map_shape: np.ndarray
    num_agents: np.ndarray
    lengths: np.ndarray
    agent_offsets: np.ndarray
    action_offsets: np.ndarray
    starts: np.ndarray
    goals: np.ndarray
    actions: np.ndarray
    labels: np.ndarray | None
    shard_files: list

    def __len__(self) -> int:
        return len(self.lengths)

    @property
    def num_samples(self) -> int:
        return int(np.sum(self.lengths.astype(np.int64) * self.num_agents))

    def episode(self, e: int) -> dict:
        a0, a1 = self.agent_offsets[e], self.agent_offsets[e + 1]
        b0, b1 = self.action_offsets[e], self.action_offsets[e + 1]
        t, n = int(self.lengths[e]), int(self.num_agents[e])
        acts = self.actions[b0:b1].reshape(t, n)
        labs = acts if self.labels is None else self.labels[b0:b1].reshape(t, n)
        return {"obstacles": self.obstacles[e], "map_shape": self.map_shape[e], "starts": self.starts[a0:a1],
                "goals": self.goals[a0:a1], "actions": acts, "labels": labs}


def load_episodes(data_dir, shard_files: Sequence[str] | None = None) -> EpisodeSet:
    """Load shards (default: every shard of the manifest, in shard order) -> :class:`EpisodeSet`."""
    shard_files = shards.shard_names(KIND, data_dir, shard_files)
    parts = shards.read_shards(data_dir, shard_files)
    if not parts:
        raise ValueError(f"{data_dir}: no shards")
    has_labels = ["labels" in p for p in parts]
    if any(has_labels) and not all(has_labels):
        raise ValueError(f"{data_dir}: some shards carry labels and some do not")
    cat = lambda k: np.concatenate([p[k] for p in parts])

    def offsets(k):  # re-base per-shard offsets
        out, base = [np.zeros(1, np.int64)], 0
        for p in parts:
            out.append(p[k][1:] + base)
            base += int(p[k][-1])
        return np.concatenate(out)

    sizes = {p["obstacles"].shape[1:] for p in parts}
    if len(sizes) != 1:
        raise ValueError(f"{data_dir}: shards padded to different sizes {sorted(sizes)}")
    ep = EpisodeSet(
        obstacles=cat("obstacles"), map_shape=cat("map_shape"), num_agents=cat("num_agents"),
        lengths=cat("lengths"), agent_offsets=offsets("agent_offsets"), action_offsets=offsets("action_offsets"),
        starts=cat("starts").astype(np.int32), goals=cat("goals").astype(np.int32), actions=cat("actions"),
        labels=cat("labels") if all(has_labels) else None, shard_files=list(shard_files))
    if len(ep.actions) != ep.action_offsets[-1] or len(ep.starts) != ep.agent_offsets[-1]:
        raise ValueError(f"{data_dir}: shard arrays and offsets disagree")
    if ep.actions.size and (ep.actions.min() < 0 or ep.actions.max() > 4):
        raise ValueError(f"{data_dir}: actions outside 0..4")
    if ep.labels is not None and ep.labels.size and (ep.labels.min() < 0 or ep.labels.max() > 4):
        raise ValueError(f"{data_dir}: labels outside 0..4")
    return ep
