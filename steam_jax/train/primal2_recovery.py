"""On-policy recovery data for PRIMAL2: expert plans that start from the policy's own failure states.

Imitating one-shot expert plans leaves PRIMAL2 with no examples of getting out of the jams it makes
itself. Measured on the step-549 run checkpoint, on 8 held-out 40x40 mazes: one agent alone reaches
its goal in 7 of 8 episodes, but with 4 agents only 1 of 8 episodes is solved (ISR 0.56).
The agents meet in corridors and neither backs off. This is the DAgger / MAPF-GPT-DDG remedy
(``steam_jax.train.ddg`` does it for MAPF-GPT) in the PRIMAL2 data format. One recovery shard is:

1. **instances**: episodes ``j`` of a ``Primal2DataConfig`` (its generator, sizes and densities; use a
   ``map_seed_offset`` apart from the base data's);
2. **rollout**: the policy (argmax, soft collisions, ``finish``, ``max_steps``), batched per agent
   count, trajectories recorded (``ddg.policy_rollout_fn`` / ``ddg.run_episodes``);
3. **failure point**: ``ddg.detect_failures`` finds the first window of ``window`` steps with a
   deadlocked pair or a stalled agent; ``t`` is its end (``anchor='end'``, the jam itself) or its
   start (``'start'``). In an unsolved episode with neither, ``t`` is the step of the lowest summed
   cost-to-go. A solved episode's failure is kept only if the policy needed at least
   ``min_gain`` more steps from ``t`` than the expert does (DDG's test). Under ``finish`` an arrived agent
   keeps reporting its goal cell, and an active agent may stand there; then ``t`` moves back to the
   latest step where every agent's cell is distinct;
4. **expert**: ``primal2_data.solve_episode`` from the joint state at ``t`` (LaCAM + LNS, validated and
   replayed in the JAX env). Arrived agents start on their goals, so N is unchanged and the episode fits
   the trainer's lanes. LaCAM keeps them on their goals, and the ``finish`` replay lets them vanish,
   which keeps the plan valid;
5. **episode**: ``{obstacles, starts = positions[t], goals, actions = the plan}``. This is plain expert
   data, started in a state the policy reached, so no ``labels`` are needed. The LSTM starts from a
   zero carry, as every training episode does.

``generate_recovery_dataset`` writes ``recovery_NNNNN.npz`` shards (the ``primal2_data`` shard format)
into a *union* dataset directory. Its manifest lists the base dataset's shards first (symlinked, with
their names unchanged, so a run that trained on the base data resumes on the union with the same
cursor), then the recovery shards. The trainer picks new shards up at each lane group's next epoch.
Rerunning continues: finished shards are kept, and the manifest is rewritten after every shard.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

from steam_jax._checks import check_at_least, check_choice
from steam_jax.resumable import file_digest
from steam_jax.train import primal2_data as pdata
from steam_jax.train import shards

RECOVERY_PREFIX = "recovery_"


@dataclasses.dataclass(frozen=True)
class RecoveryConfig:
    """How recovery shards are made (stored in the union manifest; a rerun must match it).

    Attributes:
      data: the instance generator (``Primal2DataConfig``; its ``agents`` must include the trainer's
        lane counts, its ``pad_to`` must equal the base data's).
      max_steps: rollout length. window: failure window (steps). The default, 32, is longer than
        DDG's 8: with 8, a PRIMAL2 rollout on a crowded map "stalls" at step 0 (some agent waits 8
        steps at the start, as expert plans do too), and the recovery episode is then just the
        original instance (measured: 3 of 4 episodes at t = 0). min_gain: see module docstring.
      dtype: network compute of the rollout ('float32' or 'bfloat16'). chunk: episodes per jitted call.
      anchor: where the recovery episode starts. 'end' (default) is the failure window's end
        ``t + window``, capped at the episode's last step: the jam the policy made, so the expert shows
        the way out of it. 'start' is the window's start (DDG's choice: the state from which the
        policy made no progress). PRIMAL2's stalls often begin at step 0: in 17 of 32 probe
        rollouts of the step-599 checkpoint the first stalled window started at t = 0. The window's
        start is then the original instance, and its plan is ordinary expert data.
    """

    data: pdata.Primal2DataConfig
    max_steps: int = 256
    window: int = 32
    min_gain: int = 4
    dtype: str = "bfloat16"
    chunk: int = 16
    anchor: str = "end"

    def __post_init__(self):
        if self.max_steps < 2 or not 1 <= self.window < self.max_steps:
            raise ValueError(f"RecoveryConfig: need max_steps >= 2 and 1 <= window < max_steps, got "
                             f"{self.max_steps}, {self.window}")
        check_at_least(self, 0, ("min_gain",))
        check_at_least(self, 1, ("chunk",))
        check_choice(self, "dtype", ("float32", "bfloat16"))
        check_choice(self, "anchor", ("start", "end"))

    def to_dict(self) -> dict:
        return {"data": self.data.to_dict(), "max_steps": self.max_steps, "window": self.window,
                "min_gain": self.min_gain, "dtype": self.dtype, "chunk": self.chunk, "anchor": self.anchor}


def _distinct_step(positions, t: int) -> int:
    """The latest step <= t at which no two agents report the same cell (t = 0 always qualifies)."""
    for s in range(t, -1, -1):
        p = positions[s]
        if len({(int(r), int(c)) for r, c in p}) == len(p):
            return s
    return 0


def collect_shard(params, rcfg: RecoveryConfig, index: int) -> tuple[list[dict], dict]:
    """Episodes of recovery shard ``index`` (instances ``index * episodes_per_shard ...`` of ``rcfg.data``)
    and the shard's stats (one record per instance: failure kind, step, expert outcome)."""
    import jax

    from steam_jax import tasks as tasks_lib
    from steam_jax.env import EnvConfig
    from steam_jax.experts import plan_outcome
    from steam_jax.maps import pad_obstacles
    from steam_jax.policies.primal2 import make_primal2_policy
    from steam_jax.train import ddg

    cfg = rcfg.data
    t_start = time.time()
    insts = []
    for j in range(index * cfg.episodes_per_shard, (index + 1) * cfg.episodes_per_shard):
        meta, obst, starts, goals = pdata.episode_instance(cfg, j)
        if obst is not None:
            insts.append((meta, obst, starts, goals))
    stats = {"shard": index, "instances": len(insts), "episodes": 0, "num_samples": 0, "unsolved": 0, "invalid": 0,
             "skipped": cfg.episodes_per_shard - len(insts), "records": []}
    if insts:
        policy = make_primal2_policy(params, dtype=rcfg.dtype)
        fn = ddg.policy_rollout_fn(EnvConfig("soft", "finish", rcfg.max_steps), policy, "argmax", 1.0, True)
        shape = (cfg.pad_to, cfg.pad_to)
        task_list = [tasks_lib.make_task(o, s, g) for _, o, s, g in insts]
        keys = [jax.random.fold_in(jax.random.PRNGKey(index), k) for k in range(len(insts))]  # argmax: unused
        roll = ddg.run_episodes(fn, policy.params, task_list, keys, chunk=rcfg.chunk, shape=shape)
        det = ddg.detect_by_agents(np.stack([pad_obstacles(o, shape) for _, o, _, _ in insts]), roll["positions"],
                                    [g for *_, g in insts], roll["steps"], window=rcfg.window)
    episodes = []
    for i, (meta, obst, _, goals) in enumerate(insts):
        kind = ddg.KINDS[int(det["kind"][i])]
        rec = {"episode": meta["episode"], "num_agents": int(goals.shape[0]), "policy_steps": int(roll["steps"][i]),
               "policy_solved": bool(det["solved"][i]), "policy_ISR": float(roll["ISR"][i]), "failure": kind}
        stats["records"].append(rec)
        if kind == "none":
            continue
        t = rec["window_start"] = int(det["t"][i])
        if rcfg.anchor == "end" and kind != "unsolved":  # 'unsolved' has no window: its best step
            t = min(t + rcfg.window, int(roll["steps"][i]))
        t = _distinct_step(roll["positions"][i], t)
        rec["t"] = t
        starts = np.asarray(roll["positions"][i][t], np.int32)
        solved, rec["expert"] = plan_outcome(pdata.solve_episode, cfg, obst, starts, goals)
        if solved is None:
            stats[rec["expert"]] += 1
            continue
        actions, info = solved
        rec["expert_makespan"] = info["makespan"]
        if rec["policy_solved"] and (rec["policy_steps"] - t) - info["makespan"] < rcfg.min_gain:
            rec["kept"] = False
            continue
        rec["kept"] = True
        episodes.append({"obstacles": obst, "starts": starts, "goals": goals, "actions": actions})
        stats["episodes"] += 1
        stats["num_samples"] += int(actions.size)
    stats["seconds"] = round(time.time() - t_start, 2)
    # as in base shards: episode_meta[e] describes the shard's episode e
    stats["episode_meta"] = [r for r in stats["records"] if r.get("kept")]
    return episodes, stats


def recovery_path(out_dir, index: int) -> Path:
    return shards.shard_path(out_dir, index, prefix=RECOVERY_PREFIX)


def _write_union_manifest(out_dir: Path, base_dir: Path, setting: dict, rec_stats: dict, weight: int = 1) -> dict:
    base = pdata.read_manifest(base_dir)
    for s in base["shards"]:  # the base shards under their own names (a base run's cursor stays valid)
        link = out_dir / s["file"]
        if not link.exists():
            os.symlink((base_dir / s["file"]).resolve(), link)
    rec = [rec_stats[i] for i in sorted(rec_stats)]
    totals = {key: int(base[key] + sum(s[k] for s in rec)) for key, k, _ in pdata.KIND.totals}
    entries = [{"file": recovery_path(out_dir, s["shard"]).name, "shard": s["shard"], "num_samples": s["num_samples"],
                "episodes": s["episodes"], "recovery": True} for s in rec]
    # a recovery shard listed `weight` times is visited that many times per epoch (the mix knob)
    return shards.write_manifest(pdata.KIND, out_dir, config=base["config"], recovery=setting, **totals,
                                 num_recovery_samples=int(sum(s["num_samples"] for s in rec)),
                                 recovery_weight=int(weight), shards=list(base["shards"]) + entries * int(weight))


def generate_recovery_dataset(out_dir, checkpoint, base_dir, rcfg: RecoveryConfig, *, shards: int,
                              weight: int = 1, progress: bool = True) -> dict:
    """Write recovery shards ``0 .. shards - 1`` into the union dataset ``out_dir`` (see the module
    docstring). Resumable; a directory made with another setting (checkpoint, config, base) is refused.
    ``weight``: the manifest lists every recovery shard this many times, so the trainer visits its
    episodes that often per epoch (it changes no shard; a rerun may change it). Returns the manifest."""
    from steam_jax.policies.primal2.checkpoint import load_checkpoint

    out_dir, base_dir = Path(out_dir), Path(base_dir)
    if shards < 1 or weight < 1:
        raise ValueError("shards and weight must be >= 1")
    base = pdata.read_manifest(base_dir)  # clear errors before any compute
    if base["config"]["pad_to"] != rcfg.data.pad_to:
        raise ValueError(f"the recovery instances are padded to {rcfg.data.pad_to} but {base_dir} to "
                         f"{base['config']['pad_to']}; every shard of one dataset must share pad_to")
    if base["config"]["map_seed_offset"] == rcfg.data.map_seed_offset:
        raise ValueError(f"map_seed_offset {rcfg.data.map_seed_offset} is the base dataset's: recovery "
                         "instances must be other maps")
    params = load_checkpoint(checkpoint)
    setting = json.loads(json.dumps({"checkpoint": str(checkpoint), "sha256": file_digest(checkpoint),
                                     "base": str(base_dir.resolve()), "config": rcfg.to_dict()}))
    out_dir.mkdir(parents=True, exist_ok=True)
    man_path = out_dir / pdata.MANIFEST
    if man_path.is_file():
        old = json.loads(man_path.read_text()).get("recovery")
        if old != setting:
            diff = sorted(k for k in set(setting) | set(old or {}) if (old or {}).get(k) != setting.get(k))
            raise ValueError(f"{out_dir} holds recovery data made with another setting (differs in {diff}); "
                             "use another --out")
    rec_stats = {}
    for i in range(shards):
        path = recovery_path(out_dir, i)
        if path.is_file():
            rec_stats[i] = pdata.read_shard_stats(path)
            continue
        episodes, st = collect_shard(params, rcfg, i)
        pdata.write_shard(path, episodes, rcfg.data.pad_to, st)
        rec_stats[i] = st
        _write_union_manifest(out_dir, base_dir, setting, rec_stats, weight)
        if progress:
            kinds = {}
            for r in st["records"]:
                kinds[r["failure"]] = kinds.get(r["failure"], 0) + 1
            print(f"recovery shard {i}: {st['episodes']} episodes, {st['num_samples']} agent-steps from "
                  f"{st['instances']} rollouts ({kinds}); {st['seconds']:.0f} s", flush=True)
    return _write_union_manifest(out_dir, base_dir, setting, rec_stats, weight)
