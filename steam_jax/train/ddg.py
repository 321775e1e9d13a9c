"""Active fine-tuning of MAPF-GPT on its own failures, in the spirit of MAPF-GPT-DDG.

MAPF-GPT-DDG (Andreychuk et al., 2025) rolls the current policy out on fresh instances, finds where it
goes wrong, asks the expert (LaCAM) for the right moves *from that state*, and fine-tunes on the new
pairs mixed with the original data. Here, one round ``r = 1, 2, ...`` is:

1. **collect**: the current checkpoint acts (batched, jitted; ``DDGConfig.action_mode``, sampled by
   default as the official inference does) on ``episodes_per_round`` fresh training maps (generator
   seeds ``map_seed_offset + (r-1) * episodes_per_round + e``, disjoint from the benchmark's 0..127,
   from the held-out maps and from the base data; checked). :func:`detect_failures` (one jitted call)
   finds the first *failure point* of every episode:

   * a **deadlocked pair**: two adjacent agents, both off their goals, neither moving for ``window``
     steps, each one's cost-to-go lower in the other's cell (each blocks the other's shortest path);
   * a **stall**: an agent off its goal whose cost-to-go at ``t + window`` is not below its value at ``t``;
   * an **unsolved episode** with neither: the step where the summed cost-to-go was lowest (the closest
     the policy came to the goal configuration).

   The failure point is the window's *start* ``t`` (the state from which the policy made no progress);
   the earliest one per episode counts (one per episode, as DDG does). From the joint state at ``t``
   the expert (``steam_jax.experts.solve`` through ``data.solve_instance``: plan, validation, replay in
   the JAX env) plans to the goals; if the policy solved the episode anyway, the failure is kept only
   when the policy needed at least ``min_gain`` more steps than the expert's makespan from there (DDG's
   "cost degraded" test). The plan becomes samples with ``data.trajectory_samples`` (same tokens and
   labels as the imitation data; the history continues the policy's own last moves), keeping the first
   ``label_steps`` steps (DDG keeps 32), then ``data.filter_map_samples`` per failure (dedup, wait cap).
   The samples go to ``round_RRR/new/shard_00000.npz`` (the data-shard format, with a manifest).
2. **mix**: ``round_RRR/mix/`` = every round's new shard so far (symlinks; DAgger-style aggregation)
   plus a fresh random subset of the old dataset (pinned when the run started) so that new samples
   are a ``new_fraction`` share of the mix (against forgetting).
3. **train**: ``trainer.train`` continues the current train state (params, AdamW state, step) for
   ``steps_per_round`` steps on the mix, with the data cursor reset to the mix and a constant
   learning rate ``lr`` (the schedule is a fixed function of the global step, so rounds can be added
   later without changing earlier ones).
4. **eval**: closed-loop success (CSR, ISR) on ``eval_episodes`` held-out maps per agent count in
   ``eval_agents`` (seeds ``eval_map_seed_offset + j``), the same episodes and PRNG keys every round
   (paired). Round 0 evaluates the starting checkpoint.
5. **finish**: ``curve.jsonl`` (success vs expert samples, training samples, CPU-hours), ``curve.png``,
   ``best.json`` + ``best.msgpack`` (the best round by CSR, then ISR, then the earlier round), and
   ``state.json`` (the last finished round).

Every phase writes its result atomically and is skipped when that file exists, and the trainer resumes
exactly, so an interrupted run continues where it stopped with the same result as an uninterrupted
one (tested). CPU time of a phase that was interrupted is not counted.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import resource
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from steam_jax._io import atomic_write, atomic_write_json
from steam_jax.train import data as data_lib
from steam_jax.train._common import config_diff

RUN_FORMAT = "steam_jax.ddg_run"
RUN_VERSION = 1
#: fine-tuning schedules are constant (min_lr_ratio 1), so max_iters is only a bound
FT_MAX_ITERS = 1_000_000_000
KINDS = ("none", "deadlock", "stall", "unsolved")
NUM_HISTORY = 5
# Fields that may change between a run and its resumption (they do not change any result).
_RESUME_FREE = ("workers",)


@dataclasses.dataclass(frozen=True)
class DDGConfig:
    """One active fine-tuning run (stored in ``RUN/ddg.json``; a resumed run must match it).

    Attributes:
      episodes_per_round: training episodes rolled out per round (each on a fresh map).
      agents: agent counts, cycled over a round's episodes.
      maze_fraction: share of maze maps (the rest random), as in ``DataConfig``.
      map_seed_offset: training map ``j`` uses generator seed ``map_seed_offset + j``.
      max_episode_steps: episode length of the rollouts and the evaluation.
      action_mode, temperature: how the policy acts ('sample' at T=1 is the official protocol).
      rollout_seed: PRNG seed of the training rollouts (per round and episode).
      rollout_chunk: episodes per jitted rollout call.
      window: steps without progress that make a stall / deadlock (k).
      min_gain: for episodes the policy solved, keep a failure only if the policy took at least this
        many more steps than the expert's makespan from the failure point.
      time_limit, expert_seed: LaCAM time limit (s) and seed per failure.
      label_steps: expert steps turned into samples from the failure point (0 = the whole plan).
      workers: expert processes (does not change the result).
      steps_per_round: fine-tuning optimiser steps per round.
      lr: constant fine-tuning learning rate.
      new_fraction: share of the aggregated new samples in each round's mix (1.0 = no old data).
      mix_seed: seeds the old-data subset and the shard shuffles.
      eval_episodes: held-out maps per agent count; eval_agents: agent counts of the evaluation.
      eval_map_seed_offset: held-out map ``j`` uses seed ``eval_map_seed_offset + j``.
      eval_seed: PRNG seed of the evaluation (same keys every round).
      eval_chunk: episodes per jitted evaluation call.
      rollout_dtype: matmul compute of the policy in the rollouts and the evaluation ('float32', or
        'bfloat16': about 5x cheaper on an AMX CPU, docs/cpu_stack.md). Runs stored before the field
        existed ran float32 and resume as such.
      pad_to: maps are padded to ``pad_to x pad_to`` (one compiled shape; tokens unchanged).
    """

    episodes_per_round: int = 32
    agents: tuple = (16, 24, 32)
    maze_fraction: float = 0.9
    map_seed_offset: int = 2_000_000
    max_episode_steps: int = 128
    action_mode: str = "sample"
    temperature: float = 1.0
    rollout_seed: int = 0
    rollout_chunk: int = 16
    window: int = 16
    min_gain: int = 3
    time_limit: float = 10.0
    expert_seed: int = 0
    label_steps: int = 32
    workers: int = 1
    steps_per_round: int = 100
    lr: float = 2e-4
    new_fraction: float = 0.5
    mix_seed: int = 0
    eval_episodes: int = 32
    eval_agents: tuple = (16, 32)
    eval_map_seed_offset: int = 3_000_000
    eval_seed: int = 0
    eval_chunk: int = 16
    rollout_dtype: str = "float32"
    pad_to: int = 21

    def __post_init__(self):
        object.__setattr__(self, "agents", tuple(int(a) for a in self.agents))
        object.__setattr__(self, "eval_agents", tuple(int(a) for a in self.eval_agents))
        positive = ("episodes_per_round", "max_episode_steps", "rollout_chunk", "window", "workers",
                    "steps_per_round", "eval_episodes", "eval_chunk")
        for k in positive:
            if int(getattr(self, k)) < 1:
                raise ValueError(f"DDGConfig.{k} must be >= 1, got {getattr(self, k)}")
        if not self.agents or min(self.agents) < 1 or not self.eval_agents or min(self.eval_agents) < 1:
            raise ValueError(f"DDGConfig: agent counts must be positive, got {self.agents} / {self.eval_agents}")
        if self.window >= self.max_episode_steps:
            raise ValueError(f"DDGConfig.window={self.window} must be < max_episode_steps={self.max_episode_steps}")
        if self.action_mode not in ("argmax", "sample"):
            raise ValueError(f"DDGConfig.action_mode must be 'argmax' or 'sample', got {self.action_mode!r}")
        if self.rollout_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"DDGConfig.rollout_dtype must be 'float32' or 'bfloat16', got {self.rollout_dtype!r}")
        if not self.temperature > 0:
            raise ValueError("DDGConfig.temperature must be > 0")
        if not 0.0 <= self.maze_fraction <= 1.0:
            raise ValueError(f"DDGConfig.maze_fraction must be in [0, 1], got {self.maze_fraction}")
        if not 0.0 < self.new_fraction <= 1.0:
            raise ValueError(f"DDGConfig.new_fraction must be in (0, 1], got {self.new_fraction}")
        if self.label_steps < 0 or self.min_gain < 0 or self.time_limit <= 0 or self.lr <= 0:
            raise ValueError("DDGConfig: label_steps and min_gain must be >= 0, time_limit and lr > 0")
        for k in ("map_seed_offset", "eval_map_seed_offset"):
            if getattr(self, k) < 128:
                raise ValueError(f"DDGConfig.{k}={getattr(self, k)} overlaps the benchmark's map seeds "
                                 "0..127; use 128 or more")
        if self.pad_to < 21:
            raise ValueError("DDGConfig.pad_to must be >= 21 (largest generated side)")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["agents"], d["eval_agents"] = list(self.agents), list(self.eval_agents)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "DDGConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        if set(d) - known:
            raise ValueError(f"DDGConfig: unknown keys {sorted(set(d) - known)}")
        return cls(**{k: tuple(v) if k in ("agents", "eval_agents") else v for k, v in d.items()})

    def map_config(self, offset: int) -> data_lib.DataConfig:
        """The ``DataConfig`` whose ``instance_for`` makes this run's maps from seed ``offset`` on."""
        return data_lib.DataConfig(maze_fraction=self.maze_fraction, map_seed_offset=offset, pad_to=self.pad_to,
                                   agents=self.agents)


# ----------------------------------------------------------------------------- failure detection


def _detect_one(obstacles, positions, goals, steps, window: int):
    from steam_jax import cost2go

    k = window
    fields = cost2go.distance_fields(obstacles, goals)  # (N, H, W), +inf on obstacles
    t1, n, _ = positions.shape
    ag = jnp.arange(n)
    d = fields[ag[None, :], positions[..., 0], positions[..., 1]]  # (T+1, N) cost-to-go along the episode
    nw = t1 - k  # window starts 0 .. T - k
    valid = jnp.arange(nw) + k <= steps  # the window ends inside the episode
    d0, d1 = d[:nw], d[k:]
    stall = valid[:, None] & (d1 >= d0) & (d1 > 0)
    moved = jnp.any(positions[1:] != positions[:-1], axis=-1)  # (T, N)
    cm = jnp.concatenate([jnp.zeros((1, n), jnp.int32), jnp.cumsum(moved.astype(jnp.int32), axis=0)])
    still = (cm[k:] - cm[:nw]) == 0  # no move in [t, t + k]
    p0 = positions[:nw]
    adj = (jnp.abs(p0[:, :, None, 0] - p0[:, None, :, 0]) + jnp.abs(p0[:, :, None, 1] - p0[:, None, :, 1])) == 1
    into = fields[ag[None, :, None], p0[:, None, :, 0], p0[:, None, :, 1]] < d0[:, :, None]  # [t, i, j]
    stuck = still & (d0 > 0)
    dl = valid[:, None, None] & adj & into & jnp.swapaxes(into, 1, 2) & stuck[:, :, None] & stuck[:, None, :]
    any_dl = dl.any(axis=(1, 2))
    any_st = stall.any(axis=1)
    hit = any_dl | any_st
    found = hit.any()
    t_hit = jnp.argmax(hit)
    solved = jnp.all(d[steps] == 0)
    total = jnp.where(jnp.arange(t1) <= steps, d.sum(axis=1), jnp.inf)
    t_best = jnp.argmin(total)  # first step with the lowest summed cost-to-go
    t = jnp.where(found, t_hit, jnp.where(solved, -1, t_best)).astype(jnp.int32)
    kind = jnp.where(found, jnp.where(any_dl[t_hit], 1, 2), jnp.where(solved, 0, 3)).astype(jnp.int32)
    dl_t = jnp.triu(dl[t_hit], 1)
    flat = jnp.argmax(dl_t.reshape(-1))
    pair = jnp.where(any_dl[t_hit] & found, jnp.stack([flat // n, flat % n]), -1).astype(jnp.int32)
    agents = jnp.where(kind == 1, dl[t_hit].any(axis=1), jnp.where(kind == 2, stall[t_hit], d[t_best] > 0))
    return {"t": t, "kind": kind, "pair": pair, "agents": agents & (kind > 0), "solved": solved}


@functools.partial(jax.jit, static_argnames=("window",))
def _detect_batch(obstacles, positions, goals, steps, window):
    from jax import lax

    return lax.map(lambda xs: _detect_one(*xs, window), (obstacles, positions, goals, steps))


def detect_failures(obstacles, positions, goals, steps, *, window: int) -> dict:
    """First failure point of every episode (one jitted call; ``lax.map`` over episodes bounds memory).

    Args:
      obstacles: (B, H, W) bool (padding with obstacles is fine); positions: (B, T + 1, N, 2) recorded
        trajectories (rows after an episode's end repeat its final positions); goals: (B, N, 2);
      steps: (B,) steps each episode ran; window: k (static).
    Returns:
      numpy dict: ``t`` (B,) failure step (-1: none), ``kind`` (B,) index into ``KINDS``
      (0 none, 1 deadlock, 2 stall, 3 unsolved), ``pair`` (B, 2) the first deadlocked pair (i < j; -1),
      ``agents`` (B, N) agents involved at ``t``, ``solved`` (B,).
    """
    positions = np.asarray(positions, np.int32)
    if positions.ndim != 4 or positions.shape[-1] != 2:
        raise ValueError(f"positions must be (B, T + 1, N, 2), got {positions.shape}")
    if not 1 <= window < positions.shape[1]:
        raise ValueError(f"window={window} must be in 1..T (T = {positions.shape[1] - 1})")
    out = _detect_batch(jnp.asarray(obstacles, bool), jnp.asarray(positions), jnp.asarray(goals, jnp.int32),
                        jnp.asarray(steps, jnp.int32), window=int(window))
    return {k: np.asarray(v) for k, v in out.items()}


def _detect_by_agents(obstacles, positions: list, goals: list, steps, *, window: int) -> dict:
    """:func:`detect_failures` over episodes of mixed agent counts (a round cycles through several):
    one call per agent count, results put back in episode order (``agents`` / ``pair`` as lists)."""
    groups: dict[int, list[int]] = {}
    for i, g in enumerate(goals):
        groups.setdefault(int(np.shape(g)[0]), []).append(i)
    b = len(goals)
    out = {"t": np.zeros(b, np.int32), "kind": np.zeros(b, np.int32), "solved": np.zeros(b, bool),
           "pair": [None] * b, "agents": [None] * b}
    steps = np.asarray(steps)
    for _, idx in sorted(groups.items()):
        d = detect_failures(obstacles[idx], np.stack([positions[i] for i in idx]),
                            np.stack([goals[i] for i in idx]), steps[idx], window=window)
        for row, i in enumerate(idx):
            for k in ("t", "kind", "solved"):
                out[k][i] = d[k][row]
            out["pair"][i], out["agents"][i] = d["pair"][row], d["agents"][row]
    return out


# ----------------------------------------------------------------------------- rollouts


@functools.lru_cache(maxsize=8)
def _rollout_fn(env_config, gpt_config, action_mode: str, temperature: float, record: bool,
                dtype: str = "float32"):
    """Jitted ``(params, tasks, keys) -> RolloutOutput`` for MAPF-GPT of ``gpt_config`` (params traced,
    so one compilation serves every round)."""
    from steam_jax.policies.mapf_gpt import init_params, make_mapf_gpt_policy

    policy = make_mapf_gpt_policy(gpt_config, init_params(gpt_config, jax.random.PRNGKey(0)),  # template params
                                  dtype=dtype)
    return policy_rollout_fn(env_config, policy, action_mode, temperature, record)


def policy_rollout_fn(env_config, policy, action_mode: str, temperature: float, record: bool):
    """Jitted ``(params, tasks, keys) -> RolloutOutput`` for any ``Policy`` (batched episodes)."""
    from steam_jax import runner

    return jax.jit(functools.partial(runner.batch_rollout, env_config, policy, action_mode=action_mode,
                              temperature=temperature, record=record))


def run_episodes(fn, params, tasks: list, keys, *, chunk: int, shape, done: dict | None = None,
                 on_chunk=None) -> dict:
    """Run ``tasks`` (single-episode Tasks, grouped by agent count) in chunks of ``chunk`` episodes
    (the last chunk padded by repeating its last episode, so one compiled shape serves all) -> numpy
    dict of per-episode lists: ``positions`` (T+1, N, 2), ``actions`` (T, N), ``steps``, ``CSR``, ``ISR``
    (only trajectories when ``fn`` records).

    Resuming (metrics only): ``done`` maps episode index -> ``{"steps", "CSR", "ISR"}`` of an earlier
    run of the same call; a chunk whose episodes are all there is not run again. Chunks are the same
    whatever ``done`` holds, so the result equals an uninterrupted run's bit for bit. ``on_chunk(new)``
    gets each chunk's episodes, keyed the same way, after it ran."""
    from steam_jax import tasks as tasks_lib

    done = done or {}
    out = {"positions": [None] * len(tasks), "actions": [None] * len(tasks), "steps": np.zeros(len(tasks), np.int64),
           "CSR": np.zeros(len(tasks)), "ISR": np.zeros(len(tasks))}
    groups: dict[int, list[int]] = {}
    for i, t in enumerate(tasks):
        groups.setdefault(int(np.shape(t.starts)[0]), []).append(i)
    for _, idx in sorted(groups.items()):
        size = min(chunk, len(idx))
        for c in range(0, len(idx), chunk):
            part = idx[c:c + chunk]
            if all(i in done for i in part):
                for i in part:
                    out["steps"][i], out["CSR"][i], out["ISR"][i] = done[i]["steps"], done[i]["CSR"], done[i]["ISR"]
                continue
            pad = part + [part[-1]] * (size - len(part))
            batch = tasks_lib.batch_tasks([tasks[i] for i in pad], shape)
            o = fn(params, batch, jnp.stack([keys[i] for i in pad]))
            m = jax.tree_util.tree_map(np.asarray, o.metrics)
            pos, act = np.asarray(o.positions), np.asarray(o.actions)
            for row, i in enumerate(part):
                out["steps"][i] = int(m["steps"][row])
                out["CSR"][i], out["ISR"][i] = float(m["CSR"][row]), float(m["ISR"][row])
                if pos.shape[1]:
                    out["positions"][i], out["actions"][i] = pos[row], act[row]
            if on_chunk is not None:
                on_chunk({i: {"steps": int(out["steps"][i]), "CSR": float(out["CSR"][i]), "ISR": float(out["ISR"][i])}
                          for i in part})
    return out


def _instances(cfg: DDGConfig, offset: int, pairs):
    """``[(name, grid, starts, goals)]`` for (map index, agents) pairs of the map range at ``offset``."""
    mc = cfg.map_config(offset)
    res = []
    for j, n in pairs:
        name, _, grid, starts, goals = data_lib.instance_for(mc, j, n, 0)
        res.append((name, grid, starts, goals))
    return res


def _tasks(instances):
    from steam_jax import tasks as tasks_lib

    return [tasks_lib.make_task(g, s, gl) for _, g, s, gl in instances]


# ----------------------------------------------------------------------------- expert labels


def _solve_job(args):
    """Expert plan from a failure state (module level: runs in worker processes)."""
    from steam_jax.experts import InvalidPlanError, NoSolutionError

    grid, starts, goals, time_limit, seed, pad_to = args
    t0 = time.time()
    try:
        paths = data_lib.solve_instance(grid, starts, goals, time_limit=time_limit, seed=seed, pad_to=pad_to)
        return paths, "solved", time.time() - t0
    except NoSolutionError as e:
        return None, f"unsolved ({e.reason})", time.time() - t0
    except InvalidPlanError as e:
        return None, f"invalid ({e})", time.time() - t0


def failure_samples(grid, paths, goals, prefix_actions, *, pad_to, label_steps: int):
    """Samples of an expert plan that starts at a failure state, as ``data.py`` makes them.

    ``data.trajectory_samples`` (with the policy's last moves as ``prefix_actions``, so the first
    observation's history is the one the policy had), keep the first ``label_steps`` timesteps of every
    agent (0 = all), then ``data.filter_map_samples`` (dedup, wait-at-goal cap; labels in 0..4).
    Returns ``(tokens (M, 256) int8, labels (M,) int8, stats)``.
    """
    tok, lab = data_lib.trajectory_samples(grid, paths, goals, pad_to=pad_to, prefix_actions=prefix_actions)
    t1 = len(paths)
    if label_steps:
        keep = np.tile(np.arange(t1) < label_steps, goals.shape[0])  # agent-major rows: index a * (T+1) + t
        tok, lab = tok[keep], lab[keep]
    return data_lib.filter_map_samples(tok, lab)


def collect_failures(cfg: DDGConfig, instances, rollout: dict, *, progress: bool = False):
    """Detect failures in recorded rollouts, label them with the expert, build samples.

    Args:
      instances: ``[(name, grid (H, W), starts, goals)]`` of the episodes (unpadded grids).
      rollout: :func:`run_episodes` output with trajectories.
    Returns:
      ``(tokens, labels, records)``: the round's samples (unshuffled, episode order) and one record per
      episode (failure kind / step / agents, expert outcome, samples kept).
    """
    import multiprocessing as mp

    b = len(instances)
    shape = (cfg.pad_to, cfg.pad_to)
    obst = np.stack([_pad(g, shape) for _, g, _, _ in instances])
    det = _detect_by_agents(obst, rollout["positions"], [gl for *_, gl in instances], rollout["steps"],
                            window=cfg.window)
    records, jobs = [], []
    for i, (name, grid, _, goals) in enumerate(instances):
        t, kind = int(det["t"][i]), KINDS[int(det["kind"][i])]
        rec = {"map": name, "agents": int(goals.shape[0]), "steps": int(rollout["steps"][i]),
               "solved": bool(det["solved"][i]), "ISR": float(rollout["ISR"][i]), "failure": kind, "t": t,
               "involved": np.flatnonzero(det["agents"][i]).tolist()}
        if kind == "deadlock":
            rec["pair"] = det["pair"][i].tolist()
        records.append(rec)
        if kind != "none":
            jobs.append((i, (grid, rollout["positions"][i][t], goals, cfg.time_limit, cfg.expert_seed, cfg.pad_to)))
    if progress:
        print(f"  {b} episodes: " + ", ".join(f"{k} {sum(r['failure'] == k for r in records)}" for k in KINDS), flush=True)
    if cfg.workers > 1 and len(jobs) > 1:
        with mp.get_context("spawn").Pool(min(cfg.workers, len(jobs))) as pool:
            results = pool.map(_solve_job, [a for _, a in jobs])  # order kept: deterministic
    else:
        results = [_solve_job(a) for _, a in jobs]
    toks, labs = [], []
    for (i, _), (paths, status, secs) in zip(jobs, results):
        rec, t, goals = records[i], records[i]["t"], instances[i][3]
        rec["expert"], rec["expert_s"] = status, round(secs, 3)
        if paths is None:
            continue
        rec["expert_makespan"] = int(len(paths) - 1)
        if rec["solved"]:
            gain = (rec["steps"] - t) - rec["expert_makespan"]
            rec["gain"] = int(gain)
            if gain < cfg.min_gain:
                rec["kept"] = False
                continue
        prefix = rollout["actions"][i][max(0, t - NUM_HISTORY):t]
        tok, lab, st = failure_samples(instances[i][1], paths, goals, prefix, pad_to=cfg.pad_to,
                                       label_steps=cfg.label_steps)
        rec["kept"], rec["samples"] = True, int(len(lab))
        toks.append(tok)
        labs.append(lab)
    tokens = np.concatenate(toks) if toks else np.zeros((0, data_lib.SEQ_LEN), np.int8)
    labels = np.concatenate(labs) if labs else np.zeros((0,), np.int8)
    return tokens, labels, records


def _pad(grid, shape):
    out = np.ones(shape, bool)
    out[: grid.shape[0], : grid.shape[1]] = grid
    return out


# ----------------------------------------------------------------------------- files


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (expert workers)."""
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def _read_json(path):
    return json.loads(Path(path).read_text())


def _write_shard(path, tokens, labels, stats) -> None:
    atomic_write(path, lambda f: np.savez(f, tokens=tokens, labels=labels, stats=np.asarray(json.dumps(stats))))


def _write_manifest(dir_, shards: list[dict], extra: dict) -> None:
    manifest = {"format": data_lib.FORMAT, "version": data_lib.VERSION, "config": None,
                "num_samples": int(sum(s["num_samples"] for s in shards)), "shards": shards, **extra}
    atomic_write_json(Path(dir_) / "manifest.json", manifest)


def _pin_old_data(old_data) -> dict | None:
    if old_data is None:
        return None
    m = data_lib.read_manifest(old_data)
    shards = [{"file": s["file"], "num_samples": int(s["num_samples"])} for s in m["shards"] if s["num_samples"] > 0]
    if not shards:
        raise ValueError(f"{old_data} holds no samples")
    rng = None
    cfg = m.get("config") or {}
    if "map_seed_offset" in cfg:
        n_maps = cfg.get("maps_per_shard", 1) * (1 + max(int(s["shard"]) for s in m["shards"]))
        rng = [int(cfg["map_seed_offset"]), int(cfg["map_seed_offset"]) + n_maps]
    return {"dir": str(Path(old_data).resolve()), "shards": shards, "map_seeds": rng}


def _sample_old(old: dict, n: int, seed) -> tuple[np.ndarray, np.ndarray]:
    """``n`` distinct random samples of the pinned old dataset (all of it when it has fewer)."""
    counts = np.array([s["num_samples"] for s in old["shards"]], np.int64)
    total = int(counts.sum())
    rng = np.random.default_rng(seed)
    idx = np.arange(total) if n >= total else np.sort(rng.choice(total, size=n, replace=False))
    starts = np.concatenate([[0], np.cumsum(counts)])
    toks, labs = [], []
    for k, s in enumerate(old["shards"]):
        sel = idx[(idx >= starts[k]) & (idx < starts[k + 1])] - starts[k]
        if len(sel):
            t, lab, _ = data_lib.load_dataset(old["dir"], [s["file"]])
            toks.append(t[sel])
            labs.append(lab[sel])
    return np.concatenate(toks), np.concatenate(labs)


# ----------------------------------------------------------------------------- the loop


class _Run:
    """Paths and bookkeeping of one run directory."""

    def __init__(self, run_dir):
        self.dir = Path(run_dir)

    def round_dir(self, r: int) -> Path:
        return self.dir / f"round_{r:03d}"

    @property
    def meta_path(self) -> Path:
        return self.dir / "ddg.json"

    @property
    def state_path(self) -> Path:
        return self.dir / "state.json"

    def completed(self) -> int:
        return int(_read_json(self.state_path)["completed_round"]) if self.state_path.is_file() else -1

    def trained(self, r: int) -> bool:
        p = self.round_dir(r) / "train.json"
        return r >= 1 and p.is_file() and not _read_json(p).get("skipped")

    def current(self, r: int) -> tuple[Path, Path]:
        """(train state, policy checkpoint) after round ``r`` (the latest round <= r that trained)."""
        for i in range(r, 0, -1):
            if self.trained(i):
                d = self.round_dir(i) / "train"
                return d / "train_state.msgpack", d / "policy.msgpack"
        return self.dir / "init_state.msgpack", self.dir / "init_policy.msgpack"


def _check_seed_ranges(cfg: DDGConfig, rounds: int, old: dict | None) -> None:
    train = (cfg.map_seed_offset, cfg.map_seed_offset + rounds * cfg.episodes_per_round)
    held = (cfg.eval_map_seed_offset, cfg.eval_map_seed_offset + cfg.eval_episodes)
    overlap = lambda a, b: a[0] < b[1] and b[0] < a[1]
    if overlap(train, held):
        raise ValueError(f"training map seeds {train[0]}..{train[1] - 1} ({rounds} rounds) overlap the held-out "
                         f"map seeds {held[0]}..{held[1] - 1}; move --eval-map-seed-offset or --map-seed-offset")
    if old is not None and old.get("map_seeds") and overlap(tuple(old["map_seeds"]), held):
        a, b = old["map_seeds"]
        raise ValueError(f"the old dataset's map seeds {a}..{b - 1} overlap the held-out map seeds "
                         f"{held[0]}..{held[1] - 1}: the evaluation would not be held out")


def _init_run(run: _Run, cfg: DDGConfig, *, init_train_state, init_checkpoint, train_config, old_data,
              rounds: int, ckpt_every_s):
    """Create ``ddg.json`` + the initial train state on the first call; check them on later calls.
    Returns ``(ft_train_config, pinned_old_data)``."""
    from steam_jax.policies.mapf_gpt.checkpoint import load_checkpoint
    from steam_jax.train import trainer

    if run.meta_path.is_file():
        meta = _read_json(run.meta_path)
        if meta.get("format") != RUN_FORMAT:
            raise ValueError(f"{run.meta_path} is not a steam_jax DDG run")
        stored = {"rollout_dtype": "float32", **meta["ddg_config"]}  # runs from before the field ran float32
        diff = config_diff(stored, cfg.to_dict(), _RESUME_FREE, label="run")
        if diff:
            raise ValueError(f"{run.dir} holds a DDG run with another config: " + "; ".join(diff))
        for what, given in (("init", init_train_state or init_checkpoint), ("old_data", old_data)):
            stored = (meta.get(what) or {}).get("path" if what == "init" else "dir")
            if given is not None and str(Path(given).resolve()) != stored:
                raise ValueError(f"{run.dir} was started with {what} {stored}, not {Path(given).resolve()}")
        ft = trainer.TrainConfig.from_dict(meta["train_config"])
        _check_seed_ranges(cfg, rounds, meta.get("old_data"))
        if ckpt_every_s is not None:
            ft = dataclasses.replace(ft, ckpt_every_s=float(ckpt_every_s))
        return ft, meta.get("old_data")

    if (init_train_state is None) == (init_checkpoint is None):
        raise ValueError("start a DDG run from exactly one of a train state (--init-train-state) or a policy "
                         "checkpoint (--init-checkpoint)")
    old = _pin_old_data(old_data)
    _check_seed_ranges(cfg, rounds, old)
    if init_train_state is not None:
        base, params, opt_state, step, _, extra = trainer.load_train_state(init_train_state)
        src = {"kind": "train_state", "path": str(Path(init_train_state).resolve())}
    else:
        if train_config is None:
            raise ValueError("--init-checkpoint needs the training hyper-parameters (batch size, ...) as well")
        gcfg, params = load_checkpoint(init_checkpoint)
        if gcfg != train_config.model_config():
            raise ValueError(f"{init_checkpoint} holds {gcfg}, but the train config says {train_config.model_config()}")
        base, step, extra, opt_state = train_config, 0, {}, None
        src = {"kind": "checkpoint", "path": str(Path(init_checkpoint).resolve())}
    ft = dataclasses.replace(base, lr=cfg.lr, min_lr_ratio=1.0, max_iters=FT_MAX_ITERS)
    if opt_state is None:
        params = jax.tree_util.tree_map(jnp.asarray, params)
        opt_state = trainer.make_optimizer(ft).init(params)
    run.dir.mkdir(parents=True, exist_ok=True)
    trainer.save_train_state(run.dir / "init_state.msgpack", ft, params, opt_state, step=step,
                             cursor={"epoch": 0, "index": 0, "shards": []},
                             extra={"samples": int(extra.get("samples", 0)), "wall_s": float(extra.get("wall_s", 0.0))})
    trainer.export_policy_checkpoint(run.dir / "init_policy.msgpack", ft, params, {"step": step, "ddg_round": 0})
    meta = {"format": RUN_FORMAT, "version": RUN_VERSION, "ddg_config": cfg.to_dict(), "train_config": ft.to_dict(),
            "init": {**src, "step": int(step)}, "old_data": old}
    atomic_write_json(run.meta_path, meta)  # last: the marker that the run exists
    if ckpt_every_s is not None:
        ft = dataclasses.replace(ft, ckpt_every_s=float(ckpt_every_s))
    return ft, old


def evaluate_held_out(cfg: DDGConfig, gpt_cfg, params, *, dtype: str | None = None, done: dict | None = None,
                      on_chunk=None) -> dict:
    """Closed-loop CSR / ISR of MAPF-GPT ``params`` on the run's held-out episodes: maps from
    ``eval_map_seed_offset`` on, ``eval_episodes`` per agent count in ``eval_agents``, one fixed key per
    episode (the same every call, so calls pair episode by episode). ``dtype``: the policy's matmul
    compute; None = ``cfg.rollout_dtype``, as the rounds evaluate. -> means with 95 % CIs, per agent count,
    and ``per_episode`` records. ``done`` / ``on_chunk``: resume a stopped call (:func:`run_episodes`)."""
    from steam_jax.env import EnvConfig
    from steam_jax.evaluation import mean_ci

    env_cfg = EnvConfig(collision_system="soft", on_target="nothing", max_episode_steps=cfg.max_episode_steps)
    pairs = [(j, n) for n in cfg.eval_agents for j in range(cfg.eval_episodes)]
    inst = _instances(cfg, cfg.eval_map_seed_offset, pairs)
    base = jax.random.PRNGKey(cfg.eval_seed)
    keys = [jax.random.fold_in(base, k) for k in range(len(pairs))]
    fn = _rollout_fn(env_cfg, gpt_cfg, cfg.action_mode, float(cfg.temperature), False,
                     cfg.rollout_dtype if dtype is None else dtype)
    out = run_episodes(fn, params, _tasks(inst), keys, chunk=cfg.eval_chunk, shape=(cfg.pad_to, cfg.pad_to),
                       done=done, on_chunk=on_chunk)
    res = {"CSR": list(mean_ci(out["CSR"])), "ISR": list(mean_ci(out["ISR"])), "episodes": len(pairs),
           "by_agents": {}}
    for n in cfg.eval_agents:
        sel = [k for k, (_, m) in enumerate(pairs) if m == n]
        res["by_agents"][str(n)] = {"CSR": list(mean_ci(out["CSR"][sel])), "ISR": list(mean_ci(out["ISR"][sel]))}
    res["per_episode"] = [{"map": inst[k][0], "agents": m, "CSR": float(out["CSR"][k]), "ISR": float(out["ISR"][k])}
                          for k, (_, m) in enumerate(pairs)]
    return res


def _collect_round(cfg: DDGConfig, run: _Run, r: int, gpt_cfg, params, progress: bool) -> dict:
    from steam_jax.env import EnvConfig

    env_cfg = EnvConfig(collision_system="soft", on_target="nothing", max_episode_steps=cfg.max_episode_steps)
    e0 = (r - 1) * cfg.episodes_per_round
    pairs = [(e0 + e, cfg.agents[e % len(cfg.agents)]) for e in range(cfg.episodes_per_round)]
    inst = _instances(cfg, cfg.map_seed_offset, pairs)
    base = jax.random.fold_in(jax.random.PRNGKey(cfg.rollout_seed), r)
    keys = [jax.random.fold_in(base, e) for e in range(len(pairs))]
    fn = _rollout_fn(env_cfg, gpt_cfg, cfg.action_mode, float(cfg.temperature), True, cfg.rollout_dtype)
    roll = run_episodes(fn, params, _tasks(inst), keys, chunk=cfg.rollout_chunk, shape=(cfg.pad_to, cfg.pad_to))
    tokens, labels, records = collect_failures(cfg, inst, roll, progress=progress)
    perm = np.random.default_rng([cfg.mix_seed, r, 1]).permutation(len(labels))
    tokens, labels = tokens[perm], labels[perm]
    d = run.round_dir(r) / "new"
    stats = {"round": r, "num_samples": int(len(labels)),
             "label_counts": np.bincount(labels.astype(np.int64), minlength=5).tolist()}
    _write_shard(d / "shard_00000.npz", tokens, labels, stats)
    _write_manifest(d, [{"file": "shard_00000.npz", "num_samples": int(len(labels)), "shard": 0}],
                    {"label_counts": stats["label_counts"], "ddg_round": r})
    fails = {k: sum(x["failure"] == k for x in records) for k in KINDS}
    expert = {"solved": sum(x.get("expert") == "solved" for x in records),
              "failed": sum("expert" in x and x["expert"] != "solved" for x in records),
              "no_gain": sum(x.get("kept") is False for x in records)}
    return {"round": r, "samples": int(len(labels)), "failures": fails, "expert": expert,
            "rollout_CSR": float(np.mean(roll["CSR"])), "rollout_ISR": float(np.mean(roll["ISR"])),
            "episodes": records}


def _make_mix(cfg: DDGConfig, run: _Run, r: int, old: dict | None) -> dict:
    """``round_r/mix``: symlinks to every round's new shard + an old-data subset; returns its summary."""
    d = run.round_dir(r) / "mix"
    if d.exists():
        shutil.rmtree(d)  # an interrupted build (the manifest is its last file)
    d.mkdir(parents=True)
    shards, n_new = [], 0
    for i in range(1, r + 1):
        n = int(_read_json(run.round_dir(i) / "new" / "manifest.json")["num_samples"])
        if n:
            name = f"new_r{i:03d}.npz"
            os.symlink(os.path.join("..", "..", f"round_{i:03d}", "new", "shard_00000.npz"), d / name)
            shards.append({"file": name, "num_samples": n})
            n_new += n
    n_old = 0
    if old is not None and n_new and cfg.new_fraction < 1.0:
        want = int(round(n_new * (1.0 - cfg.new_fraction) / cfg.new_fraction))
        tok, lab = _sample_old(old, want, [cfg.mix_seed, r, 2])
        _write_shard(d / "old.npz", tok, lab, {"round": r, "num_samples": int(len(lab)), "from": old["dir"]})
        shards.insert(0, {"file": "old.npz", "num_samples": int(len(lab))})
        n_old = int(len(lab))
    summary = {"new_samples": n_new, "old_samples": n_old, "shards": [s["file"] for s in shards]}
    _write_manifest(d, shards, {"ddg_mix": summary})
    return summary


def _train_round(cfg: DDGConfig, run: _Run, r: int, ft, old, progress: bool, time_left) -> dict | None:
    """Fine-tune round ``r``; returns the train summary, or None when the time budget ran out first."""
    from steam_jax.train import trainer

    rd = run.round_dir(r)
    mix_manifest = rd / "mix" / "manifest.json"
    mix = _read_json(mix_manifest)["ddg_mix"] if mix_manifest.is_file() else _make_mix(cfg, run, r, old)
    total = mix["new_samples"] + mix["old_samples"]
    if mix["new_samples"] == 0 or total < ft.batch_size:
        why = ("no expert samples yet" if mix["new_samples"] == 0 else
               f"{total} samples in the mix, fewer than one batch ({ft.batch_size})")
        if progress:
            print(f"  round {r}: training skipped ({why})", flush=True)
        return {"skipped": why, "mix": mix}
    start_state, start_meta = rd / "start_state.msgpack", rd / "train_start.json"
    out_dir = rd / "train"
    if not start_meta.is_file():
        prev_state, _ = run.current(r - 1)
        _, params, opt_state, step, _, extra = trainer.load_train_state(prev_state, ft)
        trainer.save_train_state(start_state, ft, params, opt_state, step=step,
                                 cursor={"epoch": 0, "index": 0, "shards": mix["shards"]}, extra=extra)
        atomic_write_json(start_meta, {"start_step": int(step), "from": str(prev_state.relative_to(run.dir))})
    start_step = int(_read_json(start_meta)["start_step"])
    target = start_step + cfg.steps_per_round
    resume = (out_dir / trainer.STATE_FILE).is_file()
    s = trainer.train(ft, rd / "mix", out_dir, resume=resume, resume_from=None if resume else start_state,
                      stop_step=target, time_budget_s=time_left(), progress=progress, plot=False)
    if s["step"] < target:
        return None
    return {"start_step": start_step, "end_step": int(s["step"]), "mix": mix,
            "train_samples": int((s["step"] - start_step) * ft.batch_size),
            "last_loss": s.get("loss"), "last_acc": s.get("acc")}


def _plot_curve(rows, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, key, label in ((axes[0], "expert_samples_total", "expert samples added"),
                           (axes[1], "cpu_hours_total", "CPU-hours")):
        x = [row[key] for row in rows]
        for m, c in (("CSR", "C0"), ("ISR", "C1")):
            y = np.array([row[m] for row in rows])
            e = np.array([row[m + "_ci"] for row in rows])
            ax.errorbar(x, y, yerr=e, fmt="o-", color=c, label=m, capsize=3)
        b = [row for row in rows if row["best"]]
        if b:
            ax.plot([b[0][key]], [b[0]["CSR"]], "*", ms=14, color="C3", label=f"best (round {b[0]['round']})")
        ax.set_xlabel(label)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("held-out success")
    axes[0].legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _finish_round(run: _Run, r: int, plot: bool) -> dict:
    """Rewrite curve.jsonl / best.json / best.msgpack from the phase files of rounds 0..r, then state.json."""
    from steam_jax.train.trainer import STATE_FILE

    rows, cpu, wall, n_exp, n_train = [], 0.0, 0.0, 0, 0
    for i in range(r + 1):
        rd = run.round_dir(i)
        ev = _read_json(rd / "eval.json")
        col = _read_json(rd / "collect.json") if i else {"samples": 0, "failures": {}, "expert": {}, "cpu_s": 0.0, "wall_s": 0.0}
        tr = _read_json(rd / "train.json") if i else {"skipped": "round 0 evaluates the start", "cpu_s": 0.0, "wall_s": 0.0}
        cpu += col["cpu_s"] + tr["cpu_s"] + ev["cpu_s"]
        wall += col["wall_s"] + tr["wall_s"] + ev["wall_s"]
        n_exp += col["samples"]
        n_train += tr.get("train_samples", 0)
        rows.append({"round": i, "CSR": ev["CSR"][0], "CSR_ci": ev["CSR"][1], "ISR": ev["ISR"][0], "ISR_ci": ev["ISR"][1],
                     "by_agents": ev["by_agents"], "eval_episodes": ev["episodes"], "new_samples": col["samples"],
                     "expert_samples_total": n_exp, "train_samples_total": n_train,
                     "train_step": tr.get("end_step"), "train_skipped": tr.get("skipped"),
                     "failures": col["failures"], "expert": col["expert"],
                     "cpu_s_round": round(col["cpu_s"] + tr["cpu_s"] + ev["cpu_s"], 1),
                     "cpu_hours_total": round(cpu / 3600, 4), "wall_s_total": round(wall, 1)})
    best = max(rows, key=lambda row: (row["CSR"], row["ISR"], -row["round"]))
    for row in rows:
        row["best"] = row["round"] == best["round"]
    atomic_write(run.dir / "curve.jsonl", lambda f: f.write("".join(json.dumps(x) + "\n" for x in rows).encode()))
    _, best_policy = run.current(best["round"])
    atomic_write(run.dir / "best.msgpack", lambda f: f.write(best_policy.read_bytes()))
    atomic_write_json(run.dir / "best.json", {"round": best["round"], "CSR": best["CSR"], "ISR": best["ISR"],
                                              "policy": str(best_policy.relative_to(run.dir))})
    if plot:
        _plot_curve(rows, run.dir / "curve.png")
    atomic_write_json(run.state_path, {"completed_round": r})
    # bulky files a finished round no longer needs (rebuilt deterministically if ever wanted):
    # the mix, the round's start state, and train states other than the current and the best one
    shutil.rmtree(run.round_dir(r) / "mix", ignore_errors=True)
    (run.round_dir(r) / "start_state.msgpack").unlink(missing_ok=True)
    keep = {run.current(r)[0], run.current(best["round"])[0]}
    for i in range(1, r + 1):
        p = run.round_dir(i) / "train" / STATE_FILE
        if p not in keep:
            p.unlink(missing_ok=True)
    return {"rows": rows, "best": best}


def run_ddg(cfg: DDGConfig, run_dir, *, rounds: int, init_train_state=None, init_checkpoint=None,
            train_config=None, old_data=None, time_budget_s: float | None = None, ckpt_every_s: float | None = None,
            progress: bool = True, plot: bool = True) -> dict:
    """Run (or resume) active fine-tuning in ``run_dir`` until ``rounds`` rounds are finished.

    Args:
      cfg: the run's configuration (must equal the stored one when ``run_dir`` holds a run).
      rounds: finished fine-tuning rounds to reach (round 0, the start's evaluation, is extra).
      init_train_state: start from this training checkpoint (params, AdamW state, step), e.g.
        ``checkpoints/mapf-gpt-3l128-cpu.train_state.msgpack``; or
      init_checkpoint: a policy checkpoint (params only, e.g. a converted official one) with
        ``train_config`` (a ``TrainConfig`` giving batch size, dtype, ...; fresh AdamW state, step 0).
      old_data: the base imitation dataset to mix in (its shard list is pinned at the first call).
      time_budget_s: stop before a phase (or inside training, at a checkpoint) after this many seconds.
      ckpt_every_s: trainer checkpoint cadence override (does not change results).
    Returns:
      ``{"completed_round", "best", "curve"}`` (the curve rows as in ``curve.jsonl``).
    """
    from steam_jax.policies.mapf_gpt.checkpoint import load_checkpoint

    if not isinstance(rounds, int) or rounds < 0:
        raise ValueError(f"rounds must be an int >= 0, got {rounds!r}")
    run = _Run(run_dir)
    t_start = time.time()
    time_left = lambda: None if time_budget_s is None else max(0.0, time_budget_s - (time.time() - t_start))
    out_of_time = lambda: time_budget_s is not None and time.time() - t_start >= time_budget_s
    ft, old = _init_run(run, cfg, init_train_state=init_train_state, init_checkpoint=init_checkpoint,
                        train_config=train_config, old_data=old_data, rounds=rounds, ckpt_every_s=ckpt_every_s)
    gpt_cfg = ft.model_config()
    summary = None
    for r in range(run.completed() + 1, rounds + 1):
        rd = run.round_dir(r)
        rd.mkdir(parents=True, exist_ok=True)
        if r >= 1 and not (rd / "collect.json").is_file():
            if out_of_time():
                break
            if progress:
                print(f"round {r}: collect", flush=True)
            c0, w0 = _cpu_s(), time.time()
            _, params = load_checkpoint(run.current(r - 1)[1])
            res = _collect_round(cfg, run, r, gpt_cfg, jax.tree_util.tree_map(jnp.asarray, params), progress)
            atomic_write_json(rd / "collect.json", {**res, "cpu_s": _cpu_s() - c0, "wall_s": time.time() - w0})
        if r >= 1 and not (rd / "train.json").is_file():
            if out_of_time():
                break
            if progress:
                print(f"round {r}: train", flush=True)
            c0, w0 = _cpu_s(), time.time()
            res = _train_round(cfg, run, r, ft, old, progress, time_left)
            if res is None:
                break  # time budget ran out inside training; the trainer checkpointed
            atomic_write_json(rd / "train.json", {**res, "cpu_s": _cpu_s() - c0, "wall_s": time.time() - w0})
        if not (rd / "eval.json").is_file():
            if out_of_time():
                break
            if progress:
                print(f"round {r}: eval", flush=True)
            c0, w0 = _cpu_s(), time.time()
            _, params = load_checkpoint(run.current(r)[1])
            res = evaluate_held_out(cfg, gpt_cfg, jax.tree_util.tree_map(jnp.asarray, params))
            atomic_write_json(rd / "eval.json", {**res, "round": r, "cpu_s": _cpu_s() - c0, "wall_s": time.time() - w0})
        summary = _finish_round(run, r, plot)
        if progress:
            b = summary["best"]
            row = summary["rows"][-1]
            print(f"round {r}: held-out CSR {row['CSR']:.3f}±{row['CSR_ci']:.3f} ISR {row['ISR']:.3f}; "
                  f"{row['expert_samples_total']} expert samples; best round {b['round']} (CSR {b['CSR']:.3f})", flush=True)
    done = run.completed()
    rows = [json.loads(x) for x in (run.dir / "curve.jsonl").read_text().splitlines()] if done >= 0 else []
    best = _read_json(run.dir / "best.json") if done >= 0 else None
    return {"completed_round": done, "best": best, "curve": rows}
