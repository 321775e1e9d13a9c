"""Pieces both imitation pipelines share (MAPF-GPT: ``data``/``trainer``; PRIMAL2: ``primal2_data``/
``primal2_trainer``): the train-state file checks, the resume config diff, and the resumable shard
scheduler. One copy, so a fix to resume or shard handling reaches both policies."""

from __future__ import annotations

import json
import multiprocessing as mp
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from steam_jax._io import read_tagged_msgpack


class CheckpointMismatchError(ValueError):
    """A training checkpoint is corrupt or does not match the requested run."""


def np_tree(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def global_norm(tree):
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in jax.tree_util.tree_leaves(tree)))


def append_jsonl(path: Path, row: dict):
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


def config_diff(stored: dict, wanted: dict, free=(), allow=(), label: str = "checkpoint") -> list[str]:
    """Trajectory-relevant fields that differ (``free`` and ``allow`` fields may differ), each as
    ``"<field>: <label> <stored> vs requested <wanted>"``."""
    keys = sorted(set(stored) | set(wanted))
    return [f"{k}: {label} {stored.get(k)!r} vs requested {wanted.get(k)!r}" for k in keys
            if k not in free and k not in allow and stored.get(k) != wanted.get(k)]


def check_run_dir(out_dir, state_file: str, *, resume: bool, resume_from=None) -> None:
    """Refuse, before any compute, a start that would overwrite the train state already in ``out_dir``.

    A fresh start (neither ``resume`` nor ``resume_from``) on top of ``out_dir/state_file`` is refused,
    and so is ``resume_from`` another file while ``out_dir`` holds its own run (its checkpoints would
    be replaced by the other run's continuation; ``--resume`` alone continues the run in place)."""
    state = Path(out_dir) / state_file
    if not state.exists():
        return
    if resume_from is None:
        if not resume:
            raise ValueError(f"{state} exists: pass resume=True (--resume) to continue that run, or use another out dir")
        return
    if not Path(resume_from).exists() or not state.samefile(resume_from):
        raise ValueError(f"{state} exists and --resume-from {resume_from} would overwrite it with another run's "
                         "continuation: continue it with --resume alone (no --resume-from), or use another out dir")


def read_state_payload(path, *, fmt: str, version: int, required, kind: str) -> dict:
    """Decode a train-state msgpack file and check its format tag, version and top-level keys."""
    return read_tagged_msgpack(path, fmt=fmt, version=version, kind=f"steam_jax {kind} checkpoint",
                               noun="training checkpoint", required=required, error=CheckpointMismatchError)


def restore_opt_state(path, template, raw):
    """Optimiser state from its stored state dict, checked leaf by leaf against ``template``."""
    try:
        opt_state = serialization.from_state_dict(template, raw)
        want = jax.tree_util.tree_map(lambda x: (tuple(np.shape(x)), np.asarray(x).dtype.name), template)
        got = jax.tree_util.tree_map(lambda x: (tuple(np.shape(x)), np.asarray(x).dtype.name), opt_state)
        if want != got:
            raise ValueError("optimizer state shapes/dtypes differ from the model's")
    except Exception as e:
        raise CheckpointMismatchError(f"{path}: optimizer state does not match the model/optimiser: {e}") from e
    return jax.tree_util.tree_map(jnp.asarray, opt_state)


def refuse_other_config(out_dir, old, cfg, what: str) -> None:
    """A dataset directory made with another config is refused, naming the differing fields."""
    if old != cfg:
        new = cfg.to_dict()
        diff = {k: (v, new[k]) for k, v in old.to_dict().items() if new[k] != v}
        raise ValueError(f"{out_dir} holds a {what} with another config (field: (stored, requested)): {diff}")


def generate_shards(out_dir: Path, cfg, *, worker: Callable, read_stats: Callable, write_manifest: Callable,
                    count_key: str, budget: int, workers: int, max_shards: int | None, progress: bool,
                    unit: str, desc: str, postfix: Callable[[dict], dict]) -> dict:
    """Resumable, parallel shard generation until the shards hold ``budget`` ``count_key`` units.

    Existing shards (written atomically by ``worker``) are read back and kept; missing shard indices
    are generated in index order, ``workers`` at a time, and the manifest is rewritten after each.
    ``worker((cfg_dict, index, out_dir)) -> stats`` must be a module-level function (spawn pool).
    """
    stats = {}
    for p in sorted(out_dir.glob("shard_*.npz")):
        try:
            s = read_stats(p)
        except Exception as e:  # a shard is written atomically, so this means outside damage
            raise ValueError(f"{p} is unreadable ({e}); delete it and rerun") from e
        stats[s["shard"]] = s
    write_manifest(out_dir, cfg, stats)
    total = sum(s[count_key] for s in stats.values())
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=budget, initial=min(total, budget), unit=unit, desc=desc)
    next_index = 0
    pool = mp.get_context("spawn").Pool(workers) if workers > 1 else None
    try:
        while total < budget and (max_shards is None or next_index < max_shards):
            todo = []
            while len(todo) < workers and (max_shards is None or next_index < max_shards):
                if next_index not in stats:
                    todo.append(next_index)
                next_index += 1
            if not todo:
                break
            jobs = [(cfg.to_dict(), i, str(out_dir)) for i in todo]
            for s in (pool.imap_unordered(worker, jobs) if pool else map(worker, jobs)):
                stats[s["shard"]] = s
                total += s[count_key]
                write_manifest(out_dir, cfg, stats)
                if bar is not None:
                    bar.update(min(s[count_key], max(0, budget - bar.n)))
                    bar.set_postfix(**postfix(stats))
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        if bar is not None:
            bar.close()
    return write_manifest(out_dir, cfg, stats)
