"""DDG collection: rollouts of the current policy, the held-out evaluation, and expert labels from
each episode's failure point (see ``ddg.rounds`` for the loop and ``ddg.detect`` for the failures).

The rollouts are batched and jitted (:func:`run_episodes`, chunks of one compiled shape), on maps of
the run's generator (``DataConfig.instance_for`` from a seed offset). From the joint state at a
failure point the expert (``data.solve_instance``: plan, validation, replay in the JAX env) plans to
the goals; the plan becomes samples as ``data.py`` makes them (:func:`failure_samples`).
"""

from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from steam_jax.train import data as data_lib
from steam_jax.train import shards
from steam_jax.train.ddg.detect import KINDS, detect_by_agents, plan_cost, probe_times, unfinished, worst_window

if TYPE_CHECKING:
    from steam_jax.train.ddg.rounds import DDGConfig

NUM_HISTORY = 5  # the policy's last moves that continue into a relabelled episode's history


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


def map_instances(cfg: DDGConfig, offset: int, pairs):
    """``[(name, grid, starts, goals)]`` for (map index, agents) pairs of the map range at ``offset``."""
    mc = cfg.map_config(offset)
    res = []
    for j, n in pairs:
        name, _, grid, starts, goals = data_lib.instance_for(mc, j, n, 0)
        res.append((name, grid, starts, goals))
    return res


def make_tasks(instances):
    """Single-episode ``Task``s of :func:`map_instances`' output."""
    from steam_jax import tasks as tasks_lib

    return [tasks_lib.make_task(g, s, gl) for _, g, s, gl in instances]


def _roll(cfg: DDGConfig, gpt_cfg, params, inst, keys, *, record: bool, chunk: int, dtype: str, done=None,
          on_chunk=None) -> dict:
    """MAPF-GPT of ``gpt_cfg`` on the instances ``inst`` as the run's rollouts act (soft collisions,
    agents stay on their goals, ``max_episode_steps``, ``action_mode`` at ``temperature``)."""
    from steam_jax.env import EnvConfig

    env_cfg = EnvConfig(collision_system="soft", on_target="nothing", max_episode_steps=cfg.max_episode_steps)
    fn = _rollout_fn(env_cfg, gpt_cfg, cfg.action_mode, float(cfg.temperature), record, dtype)
    return run_episodes(fn, params, make_tasks(inst), keys, chunk=chunk, shape=(cfg.pad_to, cfg.pad_to), done=done,
                        on_chunk=on_chunk)


# ----------------------------------------------------------------------------- expert labels


def _solve_job(args):
    """Expert plan from a failure state (module level: runs in worker processes)."""
    from steam_jax.experts import InvalidPlanError, NoSolutionError

    grid, starts, goals, time_limit, seed, pad_to, refine_iters = args
    t0 = time.time()
    try:
        paths = data_lib.solve_instance(grid, starts, goals, time_limit=time_limit, seed=seed, pad_to=pad_to,
                                        refine_iters=refine_iters)
        return paths, "solved", time.time() - t0
    except NoSolutionError as e:
        return None, f"unsolved ({e.reason})", time.time() - t0
    except InvalidPlanError as e:
        return None, f"invalid ({e})", time.time() - t0


def _cost_job(args):
    """The expert's sum of costs from a recorded state (NaN if it finds no plan; worker processes)."""
    from steam_jax import experts

    grid, state, goals, time_limit, seed, refine_iters = args
    try:
        sol = experts.solve(grid, state, goals, time_limit=time_limit, seed=seed, refine=refine_iters > 0,
                            refine_iters=refine_iters or None)
    except experts.NoSolutionError:
        return float("nan")
    return float(plan_cost(np.asarray(sol.paths), goals))


def _pool_map(cfg: DDGConfig, fn, jobs: list) -> list:
    """``[fn(j) for j in jobs]``, in ``cfg.workers`` processes when there are several (order kept)."""
    import multiprocessing as mp

    if cfg.workers > 1 and len(jobs) > 1:
        with mp.get_context("spawn").Pool(min(cfg.workers, len(jobs))) as pool:
            return pool.map(fn, jobs)
    return [fn(j) for j in jobs]


def gap_failures(cfg: DDGConfig, instances, rollout: dict) -> list[dict]:
    """MAPF-GPT-DDG's failure points: per episode, the expert's cost from the recorded state every
    ``cfg.window`` steps (LaCAM + ``cfg.probe_refine_iters`` LNS iterations) and the window the policy
    lost most over (``detect.worst_window``); kept when it lost at least ``cfg.min_gain`` (``degraded``),
    else ``none``. Windows next to a state the expert could not solve are skipped.
    -> one dict per episode: ``kind``, ``t``, ``delta``, ``agents`` (unfinished at ``t``), ``solved``."""
    jobs, where, per = [], [], []
    for i, (_, grid, _, goals) in enumerate(instances):
        steps = int(rollout["steps"][i])
        pos = rollout["positions"][i]
        solved = bool(np.all(pos[steps] == goals))
        times = probe_times(steps, cfg.window)
        per.append((steps, solved, times))
        for j, t in enumerate(times):
            if not (solved and t == steps):
                jobs.append((grid, pos[t], goals, cfg.time_limit, cfg.expert_seed, cfg.probe_refine_iters))
                where.append((i, j))
    costs = [np.zeros(len(times)) for _, _, times in per]
    for (i, j), c in zip(where, _pool_map(cfg, _cost_job, jobs)):
        costs[i][j] = c
    out = []
    for i, (steps, solved, times) in enumerate(per):
        unf = unfinished(rollout["positions"][i], instances[i][3], steps)
        t, delta, _ = worst_window(unf, times, costs[i])
        hit = delta >= max(cfg.min_gain, 1)
        t = t if hit else -1
        out.append({"kind": "degraded" if hit else "none", "t": t, "delta": delta, "solved": solved,
                    "agents": unf[t] if hit else np.zeros(unf.shape[1], bool),
                    "expert_costs": [None if np.isnan(c) else int(c) for c in costs[i]]})
    return out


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
    from steam_jax.maps import pad_obstacles

    b = len(instances)
    if cfg.detector == "gap":
        gap = gap_failures(cfg, instances, rollout)
        det = {"t": [g["t"] for g in gap], "kind": [KINDS.index(g["kind"]) for g in gap],
               "solved": [g["solved"] for g in gap], "agents": [g["agents"] for g in gap]}
    else:
        obst = np.stack([pad_obstacles(g, (cfg.pad_to, cfg.pad_to)) for _, g, _, _ in instances])
        det = detect_by_agents(obst, rollout["positions"], [gl for *_, gl in instances], rollout["steps"],
                               window=cfg.window)
    records, jobs = [], []
    for i, (name, grid, _, goals) in enumerate(instances):
        t, kind = int(det["t"][i]), KINDS[int(det["kind"][i])]
        rec = {"map": name, "agents": int(goals.shape[0]), "steps": int(rollout["steps"][i]),
               "solved": bool(det["solved"][i]), "ISR": float(rollout["ISR"][i]), "failure": kind, "t": t,
               "involved": np.flatnonzero(det["agents"][i]).tolist()}
        if kind == "deadlock":
            rec["pair"] = det["pair"][i].tolist()
        if cfg.detector == "gap":
            rec["delta"], rec["expert_costs"] = gap[i]["delta"], gap[i]["expert_costs"]
        records.append(rec)
        if kind != "none":
            jobs.append((i, (grid, rollout["positions"][i][t], goals, cfg.time_limit, cfg.expert_seed, cfg.pad_to,
                             cfg.label_refine_iters)))
    if progress:
        print(f"  {b} episodes: " + ", ".join(f"{k} {sum(r['failure'] == k for r in records)}" for k in KINDS), flush=True)
    results = _pool_map(cfg, _solve_job, [a for _, a in jobs])
    toks, labs = [], []
    for (i, _), (paths, status, secs) in zip(jobs, results):
        rec, t, goals = records[i], records[i]["t"], instances[i][3]
        rec["expert"], rec["expert_s"] = status, round(secs, 3)
        if paths is None:
            continue
        rec["expert_makespan"] = int(len(paths) - 1)
        if rec["solved"] and cfg.detector != "gap":  # the gap rule has already measured the loss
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


def evaluate_held_out(cfg: DDGConfig, gpt_cfg, params, *, dtype: str | None = None, done: dict | None = None,
                      on_chunk=None) -> dict:
    """Closed-loop CSR / ISR of MAPF-GPT ``params`` on the run's held-out episodes: maps from
    ``eval_map_seed_offset`` on, ``eval_episodes`` per agent count in ``eval_agents``, one fixed key per
    episode (the same every call, so calls pair episode by episode). ``dtype``: the policy's matmul
    compute; None = ``cfg.rollout_dtype``, as the rounds evaluate. -> means with 95 % CIs, per agent count,
    and ``per_episode`` records. ``done`` / ``on_chunk``: resume a stopped call (:func:`run_episodes`)."""
    from steam_jax.evaluation import mean_ci

    pairs = [(j, n) for n in cfg.eval_agents for j in range(cfg.eval_episodes)]
    inst = map_instances(cfg, cfg.eval_map_seed_offset, pairs)
    base = jax.random.PRNGKey(cfg.eval_seed)
    keys = [jax.random.fold_in(base, k) for k in range(len(pairs))]
    out = _roll(cfg, gpt_cfg, params, inst, keys, record=False, chunk=cfg.eval_chunk,
                dtype=cfg.rollout_dtype if dtype is None else dtype, done=done, on_chunk=on_chunk)
    res = {"CSR": list(mean_ci(out["CSR"])), "ISR": list(mean_ci(out["ISR"])), "episodes": len(pairs),
           "by_agents": {}}
    for n in cfg.eval_agents:
        sel = [k for k, (_, m) in enumerate(pairs) if m == n]
        res["by_agents"][str(n)] = {"CSR": list(mean_ci(out["CSR"][sel])), "ISR": list(mean_ci(out["ISR"][sel]))}
    res["per_episode"] = [{"map": inst[k][0], "agents": m, "CSR": float(out["CSR"][k]), "ISR": float(out["ISR"][k])}
                          for k, (_, m) in enumerate(pairs)]
    return res


def collect_round(cfg: DDGConfig, r: int, gpt_cfg, params, out_dir, *, progress: bool = False) -> dict:
    """Round ``r``'s collection: MAPF-GPT ``params`` on the round's fresh training maps, failures
    labelled by the expert (:func:`collect_failures`), the samples shuffled into ``out_dir`` (one data
    shard and its manifest) -> the round's summary (failure kinds, expert outcomes, per-episode records)."""
    e0 = (r - 1) * cfg.episodes_per_round
    pairs = [(e0 + e, cfg.agents[e % len(cfg.agents)]) for e in range(cfg.episodes_per_round)]
    inst = map_instances(cfg, cfg.map_seed_offset, pairs)
    base = jax.random.fold_in(jax.random.PRNGKey(cfg.rollout_seed), r)
    keys = [jax.random.fold_in(base, e) for e in range(len(pairs))]
    roll = _roll(cfg, gpt_cfg, params, inst, keys, record=True, chunk=cfg.rollout_chunk, dtype=cfg.rollout_dtype)
    tokens, labels, records = collect_failures(cfg, inst, roll, progress=progress)
    perm = np.random.default_rng([cfg.mix_seed, r, 1]).permutation(len(labels))
    tokens, labels = tokens[perm], labels[perm]
    counts = np.bincount(labels.astype(np.int64), minlength=5).tolist()
    data_lib.write_shard(Path(out_dir) / "shard_00000.npz", tokens, labels,
                         {"round": r, "num_samples": int(len(labels)), "label_counts": counts})
    shards.write_manifest(data_lib.KIND, out_dir, config=None, num_samples=int(len(labels)), label_counts=counts,
                          ddg_round=r, shards=[{"file": "shard_00000.npz", "num_samples": int(len(labels)), "shard": 0}])
    fails = {k: sum(x["failure"] == k for x in records) for k in KINDS}
    expert = {"solved": sum(x.get("expert") == "solved" for x in records),
              "failed": sum("expert" in x and x["expert"] != "solved" for x in records),
              "no_gain": sum(x.get("kept") is False for x in records)}
    return {"round": r, "samples": int(len(labels)), "failures": fails, "expert": expert,
            "rollout_CSR": float(np.mean(roll["CSR"])), "rollout_ISR": float(np.mean(roll["ISR"])),
            "episodes": records}
