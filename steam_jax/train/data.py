"""Imitation data for MAPF-GPT: instances -> expert (LaCAM) -> replay in the JAX env -> tokens.

Pipeline (one *map* at a time, like the per-map files of MAPF-GPT's official generator; Andreychuk et
al. 2025, github.com/CognitiveAISystems/MAPF-GPT):

1. Instances: map ``j`` of the dataset is a maze (pogema-toolbox ``MazeRangeSettings`` 17..21 per side)
   or a random map (``MapRangeSettings`` 17..21, density 0.1..0.3), 90 % mazes by default, generated
   from map seed ``map_seed_offset + j`` (>= 128 by default, so never one of the benchmark's
   validation maps, seeds 0..127). On each map one task per agent count (16/24/32) and task seed is
   sampled with ``tasks.sample_task``.
2. Expert: ``experts.solve`` (LaCAM, ``time_limit`` s). Unsolved instances are skipped and counted.
3. Check: the plan is replayed in ``steam_jax.env`` (soft collisions, on_target nothing) with
   ``experts.replay_in_env``: every move must happen and every agent must arrive; the labels are the
   executed actions.
4. Tokens: one observation per agent per timestep ``t = 0..T`` (T = makespan), with the
   ``'training'`` neighbour ordering and the executed-move history; at the final timestep the newest
   history entry is ``w`` instead of the last move (the official generator's quirk).
   Labels: the executed action, 0 at ``t = T``; 5 ("wait at goal") after an agent's last move.
5. Filtering per map: exact-duplicate token rows dropped (first kept), then label-5 samples dropped
   from the end while ``#0 + #5 > len // 5``; the remaining label-5 samples become 0.
6. Shards: ``shard_NNNNN.npz`` (``tokens (M, 256) int8``, ``labels (M,) int8``, ``stats`` JSON),
   shuffled, written under a temp name and renamed, so a shard is either complete or absent; the
   ``manifest.json`` lists them. Generation is resumable (existing shards are kept), runs shards in
   parallel processes and stops once the sample budget is reached.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from steam_jax._checks import check_at_least, check_range, counts
from steam_jax.train import shards

SEQ_LEN = 256
NUM_HISTORY = 5
LABEL_GOAL_WAIT = 5
FORMAT = "steam_jax.mapf_gpt_data"
VERSION = 1


@dataclasses.dataclass(frozen=True)
class DataConfig(shards.ExpertConfig):
    """What a dataset is made of (stored in the manifest; a resumed generation must match it).

    Attributes (beyond ``shards.ExpertConfig``'s time_limit, expert_seed and pad_to; pad_to >= the
    largest side, 21):
      maps_per_shard: maps per shard file (each map gets ``len(agents) * tasks_per_map`` instances).
      maze_fraction: share of maze maps (the rest random), spread evenly over map indices.
      agents: agent counts of the instances on each map.
      tasks_per_map: task seeds per (map, agent count).
      map_seed_offset: map ``j`` uses generator seed ``map_seed_offset + j``; keep >= 128 (seeds
        0..127 are the benchmark's validation maps) and use disjoint ranges for train / validation.
      shuffle_seed: seed of the within-shard shuffle.
    """

    maps_per_shard: int = 4
    maze_fraction: float = 0.9
    agents: tuple = (16, 24, 32)
    tasks_per_map: int = 1
    map_seed_offset: int = 128
    shuffle_seed: int = 0

    def __post_init__(self):
        super().__post_init__()
        counts(self, "agents")
        check_at_least(self, 1, ("maps_per_shard", "tasks_per_map"))
        check_maps(self)


#: the MAPF-GPT benchmark's validation maps are generator seeds 0..127
BENCHMARK_SEEDS = 128
#: the largest side the MAPF-GPT map generators make (17..21)
MAX_SIDE = 21


def check_maps(cfg, offsets: tuple = ("map_seed_offset",)) -> None:
    """The map fields of a config that makes MAPF-GPT maps (``DataConfig``, DDG's run): ``maze_fraction``
    in [0, 1], ``pad_to`` >= ``MAX_SIDE`` and each seed offset of ``offsets`` >= ``BENCHMARK_SEEDS``
    (no map of the benchmark's validation sets)."""
    check_range(cfg, "maze_fraction", 0.0, 1.0)
    for k in offsets:
        if getattr(cfg, k) < BENCHMARK_SEEDS:
            raise ValueError(f"{type(cfg).__name__}.{k}={getattr(cfg, k)} overlaps the benchmark's map seeds "
                             f"0..{BENCHMARK_SEEDS - 1}; use {BENCHMARK_SEEDS} or more")
    if cfg.pad_to < MAX_SIDE:
        raise ValueError(f"{type(cfg).__name__}.pad_to must be >= {MAX_SIDE} (largest generated side)")


# ----------------------------------------------------------------------------- instances


def map_kind(cfg: DataConfig, map_index: int) -> str:
    """'maze' or 'random' for map ``map_index``: the random maps are spread evenly (every 10th at 0.9)."""
    r = 1.0 - cfg.maze_fraction
    return "random" if int((map_index + 1) * r + 1e-9) > int(map_index * r + 1e-9) else "maze"


@functools.lru_cache(maxsize=64)
def _map_grid(kind: str, seed: int) -> np.ndarray:
    from steam_jax._toolbox_generators import benchmark_obstacles

    return benchmark_obstacles(kind, seed)  # the benchmark's generators, from seeds it does not use


def instance_for(cfg: DataConfig, map_index: int, num_agents: int, task_seed: int = 0):
    """The instance ``(name, kind, obstacles (H, W) bool, starts (N, 2), goals (N, 2))``."""
    import jax

    from steam_jax import tasks

    kind = map_kind(cfg, map_index)
    seed = cfg.map_seed_offset + int(map_index)
    grid = _map_grid(kind, seed)
    key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), int(num_agents)), int(task_seed))
    task = tasks.sample_task(key, grid, int(num_agents))
    name = f"train-{kind}-seed-{seed}"
    return name, kind, grid, np.asarray(task.starts, np.int32), np.asarray(task.goals[:, 0], np.int32)


def _grid(obstacles, pad_to: int | None) -> np.ndarray:
    from steam_jax.maps import pad_obstacles

    grid = np.asarray(obstacles, bool)
    return grid if pad_to is None else pad_obstacles(grid, (pad_to, pad_to))


def solve_instance(obstacles, starts, goals, *, time_limit: float = 10.0, seed: int = 0, pad_to: int | None = None,
                   refine_iters: int = 0):
    """Expert plan, replayed and checked in the JAX env. ``refine_iters`` > 0: that many LNS iterations
    on LaCAM's first plan (``experts.solve(refine=True)``); 0 = the first plan, as the imitation data.

    Returns:
      paths (T + 1, N, 2) int32 with T the makespan (the episode ends when all agents are on goals).
    Raises:
      experts.NoSolutionError: the expert found no plan; experts.InvalidPlanError: the plan is invalid or
        the env disagrees with it.
    """
    from steam_jax.experts import checked_solve

    sol = checked_solve(obstacles, starts, goals, time_limit=time_limit, seed=seed, refine_iters=refine_iters,
                        pad_to=pad_to)
    return np.asarray(sol.paths, np.int32)


# ----------------------------------------------------------------------------- samples


def build_history(actions: np.ndarray) -> np.ndarray:
    """Executed-move history of every agent at every observation time.

    Args:
      actions: (T, N) int executed actions (step t moves ``paths[t] -> paths[t + 1]``).
    Returns:
      (T + 1, N, 5) int32, oldest first, -1 = none ('n'): at time t the actions of steps t-5..t-1.
      At the final time T (T >= 1) the newest entry is 0 ('w') instead of step T-1's move, as in the
      official training-data generator.
    """
    actions = np.asarray(actions, np.int32)
    t_len, n = actions.shape
    padded = np.concatenate([np.full((NUM_HISTORY, n), -1, np.int32), actions], axis=0)  # index j+5 = step j
    idx = np.arange(t_len + 1)[:, None] + np.arange(NUM_HISTORY)[None, :]  # (T+1, 5): steps t-5..t-1
    hist = padded[idx].transpose(0, 2, 1)  # (T+1, N, 5)
    if t_len >= 1:
        hist[t_len, :, -1] = 0
    return np.ascontiguousarray(hist)


def build_labels(actions: np.ndarray) -> np.ndarray:
    """(T, N) executed actions -> (T + 1, N) int8 labels: the action, 0 at t = T, and 5 for every t after
    the agent's last non-wait action (an agent that never moves keeps 0s)."""
    actions = np.asarray(actions, np.int32)
    t_len, n = actions.shape
    labels = np.concatenate([actions, np.zeros((1, n), np.int32)], axis=0)
    moved = labels != 0
    last = np.where(moved.any(axis=0), t_len - np.argmax(moved[::-1], axis=0), t_len + 1)  # index of last move
    t = np.arange(t_len + 1)[:, None]
    return np.where(t > last[None, :], LABEL_GOAL_WAIT, labels).astype(np.int8)


@functools.lru_cache(maxsize=None)
def _traj_tokens_fn():
    import jax

    from steam_jax import cost2go
    from steam_jax.policies.mapf_gpt.tokenizer import _tokenize

    def f(obstacles, paths, goals, history):
        fields = cost2go.distance_fields(obstacles, goals)  # computed once per trajectory
        one = lambda pos, hist: _tokenize(obstacles, pos, goals, fields, hist, None, "training")
        return jax.vmap(one)(paths, history)  # (T', N, 256)

    return jax.jit(f)


def trajectory_samples(obstacles, paths, goals, *, pad_to: int | None = None, time_block: int = 16,
                       prefix_actions=None):
    """Tokens and labels of one solved instance, in the official order (agent-major, then time).

    Args:
      obstacles: (H, W) bool; paths: (T + 1, N, 2) int (a replayed plan, ``paths[T]`` = goals);
      goals: (N, 2) int.
      pad_to: pad the map to ``pad_to x pad_to`` with obstacles (no token changes; fixed jit shapes).
      time_block: the time axis is padded to a multiple of this (fewer compilations).
      prefix_actions: optional (P, N) int actions taken *before* ``paths[0]`` (-1 = none), e.g. the
        policy's last moves when the plan starts from a state the policy reached (active fine-tuning):
        the history tokens then continue from them instead of starting from 'n'. Labels unchanged.
    Returns:
      ``tokens (N * (T + 1), 256) int8``, ``labels (N * (T + 1),) int8`` in 0..5.
    """
    import jax.numpy as jnp

    from steam_jax.experts import plan_to_actions

    paths = np.asarray(paths, np.int32)
    goals = np.asarray(goals, np.int32)
    grid = _grid(obstacles, pad_to)
    t1, n, _ = paths.shape
    if not np.array_equal(paths[-1], goals):
        raise ValueError("trajectory_samples: paths[T] must equal the goals (a solved, replayed plan)")
    actions = plan_to_actions(paths)
    if prefix_actions is None:
        hist = build_history(actions)
    else:
        pre = np.asarray(prefix_actions)
        if pre.ndim != 2 or pre.shape[1] != n or not np.issubdtype(pre.dtype, np.integer):
            raise ValueError(f"trajectory_samples: prefix_actions must be (P, {n}) integers, got "
                             f"{pre.shape} {pre.dtype}")
        if pre.size and (pre.min() < -1 or pre.max() > 4):
            raise ValueError(f"trajectory_samples: prefix_actions must lie in -1..4, got "
                             f"{int(pre.min())}..{int(pre.max())}")
        hist = build_history(np.concatenate([pre.astype(np.int32), actions]))[len(pre):]
        if len(actions) == 0 and len(pre):  # the final-step 'w' quirk belongs to a plan with moves only
            hist[-1, :, -1] = pre[-1]
    labels = build_labels(actions)
    tp = -(-t1 // time_block) * time_block
    p_pad = np.concatenate([paths, np.repeat(paths[-1:], tp - t1, axis=0)], axis=0)
    h_pad = np.concatenate([hist, np.repeat(hist[-1:], tp - t1, axis=0)], axis=0)
    tok = np.asarray(_traj_tokens_fn()(jnp.asarray(grid), jnp.asarray(p_pad), jnp.asarray(goals), jnp.asarray(h_pad)))
    tok = tok[:t1].transpose(1, 0, 2).reshape(n * t1, SEQ_LEN)  # agent-major
    return tok.astype(np.int8), labels.T.reshape(n * t1).astype(np.int8)


def dedup_samples(tokens: np.ndarray, labels: np.ndarray):
    """Drop exact-duplicate token rows (the label is not part of the key), keeping the first one.

    Returns ``(tokens, labels, num_duplicates)`` in the original order.
    """
    tokens = np.ascontiguousarray(tokens, dtype=np.int8)
    if len(tokens) == 0:
        return tokens, np.asarray(labels, np.int8), 0
    rows = tokens.view(np.dtype((np.void, tokens.shape[1])))[:, 0]
    _, first = np.unique(rows, return_index=True)
    keep = np.sort(first)
    return tokens[keep], np.asarray(labels, np.int8)[keep], len(tokens) - len(keep)


def cap_goal_waits(labels: np.ndarray):
    """The official wait-at-goal balancing, exactly.

    Scanning from the end, a label-5 sample is dropped while ``#label0 + #label5 > len // 5`` (counts
    and length of the samples still kept; converting a 5 to 0 does not change ``#0 + #5``); every
    other label-5 sample becomes 0.

    Returns ``(keep (M,) bool, new_labels (M,) int8)``; apply ``keep`` to both tokens and labels.
    """
    labels = np.asarray(labels, np.int8).copy()
    keep = np.ones(len(labels), bool)
    zeros_and_fives = int(np.sum((labels == 0) | (labels == LABEL_GOAL_WAIT)))
    length = len(labels)
    for i in np.flatnonzero(labels == LABEL_GOAL_WAIT)[::-1]:
        if zeros_and_fives > length // 5:
            keep[i] = False
            zeros_and_fives -= 1
            length -= 1
        else:
            labels[i] = 0
    return keep, labels


def filter_map_samples(tokens, labels):
    """Dedup then wait capping of one map's samples -> ``(tokens, labels in 0..4, stats)``."""
    tokens, labels, dups = dedup_samples(tokens, labels)
    keep, labels = cap_goal_waits(labels)
    return tokens[keep], labels[keep], {"duplicates": int(dups), "dropped_goal_waits": int((~keep).sum())}


# ----------------------------------------------------------------------------- shards


def write_shard(path, tokens: np.ndarray, labels: np.ndarray, stats: dict) -> Path:
    """A shard: ``tokens (M, 256) int8``, ``labels (M,) int8`` and its ``stats``, written atomically."""
    return shards.write_shard(path, stats, tokens=tokens, labels=labels)


def generate_shard(cfg: DataConfig, index: int, out_dir) -> dict:
    """Build shard ``index`` (maps ``index * maps_per_shard ...``) and write it atomically; returns its stats."""
    from steam_jax.experts import plan_outcome

    t0 = time.time()
    toks, labs = [], []
    stats = {"shard": index, "maps": [], "instances": 0, "solved": 0, "unsolved": 0, "invalid": 0,
             "raw_samples": 0, "duplicates": 0, "dropped_goal_waits": 0}
    for m in range(index * cfg.maps_per_shard, (index + 1) * cfg.maps_per_shard):
        map_tok, map_lab = [], []
        name = None
        for n in cfg.agents:
            for s in range(cfg.tasks_per_map):
                name, kind, grid, starts, goals = instance_for(cfg, m, n, s)
                stats["instances"] += 1
                paths, outcome = plan_outcome(solve_instance, grid, starts, goals, time_limit=cfg.time_limit,
                                              seed=cfg.expert_seed, pad_to=cfg.pad_to)
                stats[outcome] += 1
                if paths is None:
                    continue
                t, lb = trajectory_samples(grid, paths, goals, pad_to=cfg.pad_to)
                map_tok.append(t)
                map_lab.append(lb)
        stats["maps"].append(name)
        if map_tok:
            t, lb = np.concatenate(map_tok), np.concatenate(map_lab)
            stats["raw_samples"] += len(t)
            t, lb, st = filter_map_samples(t, lb)
            stats["duplicates"] += st["duplicates"]
            stats["dropped_goal_waits"] += st["dropped_goal_waits"]
            toks.append(t)
            labs.append(lb)
    tokens = np.concatenate(toks) if toks else np.zeros((0, SEQ_LEN), np.int8)
    labels = np.concatenate(labs) if labs else np.zeros((0,), np.int8)
    perm = np.random.default_rng([cfg.shuffle_seed, index]).permutation(len(tokens))
    tokens, labels = tokens[perm], labels[perm]
    stats["num_samples"] = int(len(tokens))
    stats["label_counts"] = np.bincount(labels.astype(np.int64), minlength=5).tolist()
    stats["seconds"] = round(time.time() - t0, 2)
    write_shard(shards.shard_path(out_dir, index), tokens, labels, stats)
    return stats


KIND = shards.DatasetKind(
    format=FORMAT, version=VERSION, noun="MAPF-GPT", command="data", config=DataConfig, build=generate_shard,
    totals=(("num_samples", "num_samples", 0), ("num_instances", "instances", 0), ("num_solved", "solved", 0),
            ("num_unsolved", "unsolved", 0), ("num_invalid", "invalid", 0), ("label_counts", "label_counts", [0] * 5)),
    entry=("instances", "solved", "unsolved", "maps"), progress=(("unsolved", "unsolved"),))
read_shard_stats = shards.read_shard_stats


def write_manifest(out_dir, cfg: DataConfig, shard_stats: dict) -> dict:
    """The dataset's ``manifest.json`` from its shards' stats (``{index: stats}``)."""
    return shards.manifest_from_stats(KIND, out_dir, cfg, shard_stats)


def read_manifest(data_dir) -> dict:
    return shards.read_manifest(KIND, data_dir)


def generate_dataset(out_dir, cfg: DataConfig = DataConfig(), *, budget: int, workers: int = 1,
                     max_shards: int | None = None, progress: bool = True) -> dict:
    """Generate shards until the dataset holds ``budget`` samples (``shards.generate_dataset``:
    resumable, parallel over shards; a directory with another ``DataConfig`` is refused)."""
    return shards.generate_dataset(KIND, out_dir, cfg, budget=budget, workers=workers, max_shards=max_shards,
                                   progress=progress)


def load_dataset(data_dir, shard_files: Sequence[str] | None = None, max_samples: int | None = None):
    """Load shards -> ``(tokens (M, 256) int8, labels (M,) int8 in 0..4, shard_files)``.

    ``shard_files`` (names inside ``data_dir``) pins an exact shard list (e.g. from a checkpoint); by
    default all shards of the manifest, in shard order. ``max_samples`` truncates (validation sets).
    """
    shard_files = shards.shard_names(KIND, data_dir, shard_files)
    parts = shards.read_shards(data_dir, shard_files)
    tokens = np.concatenate([p["tokens"] for p in parts]) if parts else np.zeros((0, SEQ_LEN), np.int8)
    labels = np.concatenate([p["labels"] for p in parts]) if parts else np.zeros((0,), np.int8)
    if max_samples is not None:
        tokens, labels = tokens[:max_samples], labels[:max_samples]
    if len(labels) and (labels.min() < 0 or labels.max() > 4):
        raise ValueError(f"{data_dir}: labels outside 0..4")
    return tokens, labels, shard_files
