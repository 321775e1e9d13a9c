"""Active fine-tuning of MAPF-GPT on its own failures, in the spirit of MAPF-GPT-DDG.

MAPF-GPT-DDG (Andreychuk et al., 2025) rolls the current policy out on fresh instances, finds where it
goes wrong, asks the expert (LaCAM) for the right moves *from that state*, and fine-tunes on the new
pairs mixed with the original data. Here, one round ``r = 1, 2, ...`` is:

1. **collect**: the current checkpoint acts (batched, jitted; ``DDGConfig.action_mode``, sampled by
   default as the official inference does) on ``episodes_per_round`` fresh training maps (generator
   seeds ``map_seed_offset + (r-1) * episodes_per_round + e``, disjoint from the benchmark's 0..127,
   from the held-out maps and from the base data; checked). ``ddg.detect.detect_failures`` (one
   jitted call) finds the first *failure point* of every episode (a deadlocked pair, a stall, or the
   closest approach of an unsolved episode): the start ``t`` of the first window without progress,
   one per episode, as DDG does. From the joint state at ``t``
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

``state.json`` records the run's progress: the last finished round and the finished phases of the
round in progress, each with its result (also written to ``round_RRR/<phase>.json``). A phase runs
unless the state records it, its result is committed to the state in one atomic write, and the
trainer resumes exactly inside a phase, so an interrupted run continues where it stopped with the
same result as an uninterrupted one (tested). CPU time of a phase that was interrupted is not
counted. Detection, collection and this loop live in ``ddg.detect``, ``ddg.collect`` and here.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from steam_jax._checks import check_at_least, check_choice, check_positive, check_range, counts
from steam_jax._io import atomic_write, atomic_write_json
from steam_jax.train import core, shards
from steam_jax.train import data as data_lib
from steam_jax.train.ddg import collect

RUN_FORMAT = "steam_jax.ddg_run"
RUN_VERSION = 1
#: fine-tuning schedules are constant (min_lr_ratio 1), so max_iters is only a bound
FT_MAX_ITERS = 1_000_000_000
# Fields that may change between a run and its resumption (they do not change any result).
_RESUME_FREE = ("workers",)
#: the phases of a round, in order (round 0 only evaluates the start)
PHASES = ("collect", "train", "eval")


@dataclasses.dataclass(frozen=True)
class DDGConfig(shards.ExpertConfig):
    """One active fine-tuning run (stored in ``RUN/ddg.json``; a resumed run must match it).

    Attributes (beyond ``shards.ExpertConfig``'s time_limit, expert_seed and pad_to: the expert's
    seconds and seed per failure, maps padded to ``pad_to x pad_to``):
      episodes_per_round: training episodes rolled out per round (each on a fresh map).
      agents: agent counts, cycled over a round's episodes.
      maze_fraction: share of maze maps (the rest random), as in ``DataConfig``.
      map_seed_offset: training map ``j`` uses generator seed ``map_seed_offset + j``.
      max_episode_steps: episode length of the rollouts and the evaluation.
      action_mode, temperature: how the policy acts ('sample' at T=1 is the official protocol).
      rollout_seed: PRNG seed of the training rollouts (per round and episode).
      rollout_chunk: episodes per jitted rollout call.
      detector: how failure points are found. ``'gap'`` (MAPF-GPT-DDG's rule,
        ``collect.gap_failures``): the expert's cost from the recorded state every ``window`` steps; the
        failure point starts the window over which the policy lost most against it, kept when it lost
        at least ``min_gain``. ``'progress'``: the first window of ``window`` steps without cost-to-go
        progress (``detect.detect_failures``); runs stored before the field existed used it.
      window: k, steps between the expert's probes (``gap``) or without progress (``progress``).
      min_gain: ``gap``: the least loss (sum-of-costs steps) of a kept failure; ``progress``: for
        episodes the policy solved, keep a failure only if the policy took at least this many more
        steps than the expert's makespan from the failure point.
      probe_refine_iters: ``gap``: LNS iterations on LaCAM's plan when the expert's cost is probed.
      label_refine_iters: LNS iterations on the labelled plan (0 = LaCAM's first plan, as the
        imitation data).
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
    detector: str = "gap"
    window: int = 16
    min_gain: int = 3
    probe_refine_iters: int = 50
    label_refine_iters: int = 0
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

    def __post_init__(self):
        super().__post_init__()
        counts(self, "agents")
        counts(self, "eval_agents")
        check_at_least(self, 1, ("episodes_per_round", "max_episode_steps", "rollout_chunk", "window", "workers",
                                 "steps_per_round", "eval_episodes", "eval_chunk"))
        if self.window >= self.max_episode_steps:
            raise ValueError(f"DDGConfig.window={self.window} must be < max_episode_steps={self.max_episode_steps}")
        check_choice(self, "action_mode", ("argmax", "sample"))
        check_choice(self, "detector", ("gap", "progress"))
        check_choice(self, "rollout_dtype", ("float32", "bfloat16"))
        check_at_least(self, 0, ("probe_refine_iters", "label_refine_iters", "label_steps", "min_gain"))
        check_positive(self, ("temperature", "lr"))
        check_range(self, "new_fraction", 0.0, 1.0, low_open=True)
        data_lib.check_maps(self, ("map_seed_offset", "eval_map_seed_offset"))

    def map_config(self, offset: int) -> data_lib.DataConfig:
        """The ``DataConfig`` whose ``instance_for`` makes this run's maps from seed ``offset`` on."""
        return data_lib.DataConfig(maze_fraction=self.maze_fraction, map_seed_offset=offset, pad_to=self.pad_to,
                                   agents=self.agents)


# ----------------------------------------------------------------------------- files


def _read_json(path):
    return json.loads(Path(path).read_text())


def _pin_old_data(old_data) -> dict | None:
    if old_data is None:
        return None
    m = data_lib.read_manifest(old_data)
    entries = [{"file": s["file"], "num_samples": int(s["num_samples"])} for s in m["shards"] if s["num_samples"] > 0]
    if not entries:
        raise ValueError(f"{old_data} holds no samples")
    rng = None
    cfg = m.get("config") or {}
    if "map_seed_offset" in cfg:
        n_maps = cfg.get("maps_per_shard", 1) * (1 + max(int(s["shard"]) for s in m["shards"]))
        rng = [int(cfg["map_seed_offset"]), int(cfg["map_seed_offset"]) + n_maps]
    return {"dir": str(Path(old_data).resolve()), "shards": entries, "map_seeds": rng}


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
    """Paths and bookkeeping of one run directory.

    ``state.json`` is ``{"completed_round": R, "phases": {phase: result}}``, ``phases`` being the
    finished phases of round R + 1. A run whose state predates the phase record (``{"completed_round":
    R}`` only, or no state yet) gets that round's phases from its result files, which it then wrote
    last."""

    def __init__(self, run_dir):
        self.dir = Path(run_dir)

    def round_dir(self, r: int) -> Path:
        return self.dir / f"round_{r:03d}"

    def phase_path(self, r: int, phase: str) -> Path:
        return self.round_dir(r) / f"{phase}.json"

    @property
    def meta_path(self) -> Path:
        return self.dir / "ddg.json"

    @property
    def state_path(self) -> Path:
        return self.dir / "state.json"

    def state(self) -> dict:
        st = _read_json(self.state_path) if self.state_path.is_file() else {"completed_round": -1}
        if "phases" not in st:
            r = int(st["completed_round"]) + 1
            st["phases"] = {ph: _read_json(self.phase_path(r, ph)) for ph in PHASES if self.phase_path(r, ph).is_file()}
        return st

    def completed(self) -> int:
        return int(self.state()["completed_round"])

    def commit(self, r: int, phase: str, result: dict) -> None:
        """Record round ``r``'s ``phase`` as done (the state's one atomic write), then its result file."""
        st = self.state()
        assert int(st["completed_round"]) + 1 == r, (st["completed_round"], r)
        atomic_write_json(self.state_path, {**st, "phases": {**st["phases"], phase: result}})
        atomic_write_json(self.phase_path(r, phase), result)

    def finish(self, r: int) -> None:
        atomic_write_json(self.state_path, {"completed_round": r, "phases": {}})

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


#: fields added after runs were stored, with the value those runs ran with
_ADDED_FIELDS = {"rollout_dtype": "float32", "detector": "progress", "probe_refine_iters": 50, "label_refine_iters": 0}


def stored_config(meta: dict) -> dict:
    """The ``DDGConfig`` dict of a stored run's ``ddg.json`` (fields it predates at the values it ran with)."""
    return {**_ADDED_FIELDS, **meta["ddg_config"]}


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
        stored = stored_config(meta)
        diff = core.config_diff(stored, cfg.to_dict(), _RESUME_FREE, label="run")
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


def _make_mix(cfg: DDGConfig, run: _Run, r: int, old: dict | None) -> dict:
    """``round_r/mix``: symlinks to every round's new shard + an old-data subset; returns its summary."""
    d = run.round_dir(r) / "mix"
    if d.exists():
        shutil.rmtree(d)  # an interrupted build (the manifest is its last file)
    d.mkdir(parents=True)
    entries, n_new = [], 0
    for i in range(1, r + 1):
        n = int(_read_json(run.round_dir(i) / "new" / shards.MANIFEST)["num_samples"])
        if n:
            name = f"new_r{i:03d}.npz"
            os.symlink(os.path.join("..", "..", f"round_{i:03d}", "new", "shard_00000.npz"), d / name)
            entries.append({"file": name, "num_samples": n})
            n_new += n
    n_old = 0
    if old is not None and n_new and cfg.new_fraction < 1.0:
        want = int(round(n_new * (1.0 - cfg.new_fraction) / cfg.new_fraction))
        tok, lab = _sample_old(old, want, [cfg.mix_seed, r, 2])
        data_lib.write_shard(d / "old.npz", tok, lab, {"round": r, "num_samples": int(len(lab)), "from": old["dir"]})
        entries.insert(0, {"file": "old.npz", "num_samples": int(len(lab))})
        n_old = int(len(lab))
    summary = {"new_samples": n_new, "old_samples": n_old, "shards": [s["file"] for s in entries]}
    shards.write_manifest(data_lib.KIND, d, config=None, num_samples=n_new + n_old, shards=entries, ddg_mix=summary)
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
    with core.figure(2, path, height=3.8) as axes:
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
    run.finish(r)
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
        ``checkpoints/mapf-gpt-2l64-cpu.train_state.msgpack``; or
      init_checkpoint: a policy checkpoint (params only, e.g. a converted official one) with
        ``train_config`` (a ``TrainConfig`` giving batch size, dtype, ...; fresh AdamW state, step 0).
      old_data: the base imitation dataset to mix in (its shard list is pinned at the first call).
      time_budget_s: stop before a phase (or inside training, at a checkpoint) after this many seconds.
      ckpt_every_s: trainer checkpoint cadence override (does not change results).
    Returns:
      ``{"completed_round", "best", "curve"}`` (the curve rows as in ``curve.jsonl``).
    """
    if not isinstance(rounds, int) or rounds < 0:
        raise ValueError(f"rounds must be an int >= 0, got {rounds!r}")
    run = _Run(run_dir)
    t_start = time.time()
    time_left = lambda: None if time_budget_s is None else max(0.0, time_budget_s - (time.time() - t_start))
    out_of_time = lambda: time_budget_s is not None and time.time() - t_start >= time_budget_s
    ft, old = _init_run(run, cfg, init_train_state=init_train_state, init_checkpoint=init_checkpoint,
                        train_config=train_config, old_data=old_data, rounds=rounds, ckpt_every_s=ckpt_every_s)
    gpt_cfg = ft.model_config()
    for r in range(run.completed() + 1, rounds + 1):
        run.round_dir(r).mkdir(parents=True, exist_ok=True)
        work = {"collect": lambda: collect.collect_round(cfg, r, gpt_cfg, _policy(run.current(r - 1)), run.round_dir(r) / "new",
                                                         progress=progress),
                "train": lambda: _train_round(cfg, run, r, ft, old, progress, time_left),
                "eval": lambda: {**collect.evaluate_held_out(cfg, gpt_cfg, _policy(run.current(r))), "round": r}}
        if not all(_phase(run, r, ph, work[ph], out_of_time, progress) for ph in (PHASES if r else ("eval",))):
            break  # out of time (inside training: the trainer checkpointed)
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


def _policy(paths):
    """The params of the policy checkpoint in ``(train state, policy checkpoint)``."""
    from steam_jax.policies.mapf_gpt.checkpoint import load_checkpoint

    return jax.tree_util.tree_map(jnp.asarray, load_checkpoint(paths[1])[1])


def _phase(run: _Run, r: int, phase: str, work, out_of_time, progress: bool) -> bool:
    """Round ``r``'s ``phase`` unless the state records it done: ``work()`` -> its result (None: stopped
    inside, resumably), committed with its CPU and wall seconds. Returns whether the phase is done
    (False: out of time, before or inside it)."""
    done = run.state()["phases"]
    if phase in done:
        if not run.phase_path(r, phase).is_file():  # the state was committed, its copy not yet written
            atomic_write_json(run.phase_path(r, phase), done[phase])
        return True
    if out_of_time():
        return False
    if progress:
        print(f"round {r}: {phase}", flush=True)
    c0, w0 = core.cpu_seconds(children=True), time.time()
    res = work()
    if res is None:
        return False
    run.commit(r, phase, {**res, "cpu_s": core.cpu_seconds(children=True) - c0, "wall_s": time.time() - w0})
    return True
