"""Datasets as shard files plus a manifest, shared by the MAPF-GPT (``data``) and PRIMAL2
(``primal2_data``) imitation data and by DDG's round data.

A dataset directory holds ``shard_NNNNN.npz`` files (each written atomically, with a JSON ``stats``
entry: its counts) and ``manifest.json``: format tag and version, the generator config, totals over
the shards and one entry per shard (``file``, ``shard``, ``num_samples`` and the kind's other
counts). Generation is resumable (existing shards are read back and kept), runs shards in parallel
processes, rewrites the manifest after every shard and stops at a sample budget.

Older PRIMAL2 datasets count a shard's samples under ``samples`` (manifest entries and shard stats);
both readers here return them under ``num_samples``.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from steam_jax._checks import check_positive
from steam_jax._io import atomic_write, atomic_write_json
from steam_jax.train.core import Config

MANIFEST = "manifest.json"
_OLD_COUNT = "samples"  # PRIMAL2 datasets written before the count was num_samples


@dataclasses.dataclass(frozen=True)
class ExpertConfig(Config):
    """The expert's settings, in every config whose samples come from expert plans: the MAPF-GPT
    (``data.DataConfig``) and PRIMAL2 (``primal2_data.Primal2DataConfig``) imitation data and DDG's
    failures (``ddg.DDGConfig``). A config sets its own defaults as class keywords (``Config``).

    Attributes:
      time_limit: the expert's (LaCAM's) seconds per instance.
      expert_seed: LaCAM's seed.
      pad_to: maps are padded bottom/right with obstacles to ``pad_to x pad_to`` (changes no
        observation; keeps jitted shapes fixed); at least the largest map side (each config checks
        its own maps).
    """

    time_limit: float = 10.0
    expert_seed: int = 0
    pad_to: int = 21

    def __post_init__(self):
        check_positive(self, ("time_limit",))


@dataclasses.dataclass(frozen=True)
class DatasetKind:
    """One family of datasets.

    Attributes:
      format, version: the manifest's tag and version (a reader refuses others).
      noun, command: the data's name and the ``steam-jax`` command that makes it (error messages).
      config: the generator config class (``to_dict`` / ``from_dict``), stored in the manifest.
      build: ``build(cfg, index, out_dir) -> stats``: makes shard ``index`` and writes it atomically
        (a module-level function: worker processes are spawned).
      totals: ``(manifest key, stats key, zero)``: sums over the shards (a list value sums
        elementwise; ``zero`` when there is no shard).
      entry: the stats keys copied into each shard's manifest entry (besides ``file``, ``shard``,
        ``num_samples``).
      unit: what a sample is, for the progress bar; progress: ``(label, stats key)`` sums shown on it.
    """

    format: str
    version: int
    noun: str
    command: str
    config: type
    build: Callable
    totals: tuple
    entry: tuple
    unit: str = "samples"
    progress: tuple = ()


def shard_path(out_dir, index: int, prefix: str = "shard_") -> Path:
    return Path(out_dir) / f"{prefix}{index:05d}.npz"


def _counted(d: dict) -> dict:
    if "num_samples" not in d and _OLD_COUNT in d:
        d = {("num_samples" if k == _OLD_COUNT else k): v for k, v in d.items()}
    return d


def write_shard(path, stats: dict, *, compress: bool = False, **arrays) -> Path:
    """``arrays`` and the JSON ``stats`` as one npz, written atomically (complete or absent)."""
    save = np.savez_compressed if compress else np.savez
    return atomic_write(path, lambda f: save(f, stats=np.asarray(json.dumps(stats)), **arrays))


def read_shard_stats(path) -> dict:
    with np.load(path) as z:
        return _counted(json.loads(str(z["stats"])))


def read_shards(data_dir, names: Sequence[str]) -> list[dict]:
    """The arrays (all but ``stats``) of the shards ``names`` inside ``data_dir``, in that order."""
    out = []
    for name in names:
        p = Path(data_dir) / name
        if not p.is_file():
            raise ValueError(f"shard {p} is missing")
        with np.load(p) as z:
            out.append({k: z[k] for k in z.files if k != "stats"})
    return out


def write_manifest(kind: DatasetKind, out_dir, *, config, shards: list[dict], **fields) -> dict:
    """Write ``out_dir/manifest.json`` (atomically) from shard entries and totals ``fields``."""
    manifest = {"format": kind.format, "version": kind.version, "config": config, **fields, "shards": shards}
    atomic_write_json(Path(out_dir) / MANIFEST, manifest)
    return manifest


def _sum(values: list, zero):
    if not values:
        return zero
    if isinstance(values[0], list):
        return np.sum(values, axis=0).astype(int).tolist()
    return int(sum(values))


def manifest_from_stats(kind: DatasetKind, out_dir, cfg, shard_stats: dict[int, dict]) -> dict:
    """Write the manifest of a generated dataset: totals and entries from each shard's stats."""
    shards = [_counted(shard_stats[i]) for i in sorted(shard_stats)]
    entries = [{"file": shard_path(out_dir, s["shard"]).name, "shard": s["shard"], "num_samples": s["num_samples"],
                **{k: s[k] for k in kind.entry}} for s in shards]
    totals = {key: _sum([s[k] for s in shards], zero) for key, k, zero in kind.totals}
    return write_manifest(kind, out_dir, config=cfg.to_dict(), shards=entries, **totals)


def read_manifest(kind: DatasetKind, data_dir) -> dict:
    """The manifest of ``data_dir``; a missing one, another format or version is a ValueError naming it."""
    path = Path(data_dir) / MANIFEST
    if not path.is_file():
        raise ValueError(f"{data_dir}: no {MANIFEST} (generate the data with `steam-jax {kind.command}` first)")
    m = json.loads(path.read_text())
    if m.get("format") != kind.format:
        raise ValueError(f"{path}: not a steam_jax {kind.noun} dataset manifest (format {m.get('format')!r})")
    if m.get("version") != kind.version:
        raise ValueError(f"{path}: unsupported {kind.noun} dataset version {m.get('version')!r}")
    m["shards"] = [_counted(s) for s in m["shards"]]
    return m


def shard_names(kind: DatasetKind, data_dir, names: Sequence[str] | None = None) -> list[str]:
    """``names``, or by default every shard of the manifest, in shard order."""
    return list(names) if names is not None else [s["file"] for s in read_manifest(kind, data_dir)["shards"]]


def _build(job):
    build, config, cfg_dict, index, out_dir = job
    return build(config.from_dict(cfg_dict), index, out_dir)


def generate_dataset(kind: DatasetKind, out_dir, cfg, *, budget: int, workers: int = 1,
                     max_shards: int | None = None, progress: bool = True) -> dict:
    """Build shards until the dataset holds ``budget`` samples (resumable; parallel over shards).

    Existing shards (written atomically by ``kind.build``) are read back and kept; missing shard
    indices are built in index order, ``workers`` at a time, and the manifest is rewritten after each.
    A directory holding a dataset of another config is refused, naming the differing fields, and a
    refused call leaves no directory behind. Returns the manifest.
    """
    out_dir = Path(out_dir)
    if int(budget) != budget or budget < 1 or workers < 1:  # before mkdir
        raise ValueError("budget and workers must be positive integers")
    if max_shards is not None and max_shards < 1:
        raise ValueError("max_shards must be >= 1")
    out_dir.mkdir(parents=True, exist_ok=True)
    if (out_dir / MANIFEST).is_file():
        old = kind.config.from_dict(read_manifest(kind, out_dir)["config"])
        if old != cfg:
            new = cfg.to_dict()
            diff = {k: (v, new[k]) for k, v in old.to_dict().items() if new[k] != v}
            raise ValueError(f"{out_dir} holds a {kind.noun} dataset with another config (field: (stored, "
                             f"requested)): {diff}")
    stats = {}
    for p in sorted(out_dir.glob("shard_*.npz")):
        try:
            s = read_shard_stats(p)
        except Exception as e:  # a shard is written atomically, so this means outside damage
            raise ValueError(f"{p} is unreadable ({e}); delete it and rerun") from e
        stats[s["shard"]] = s
    manifest_from_stats(kind, out_dir, cfg, stats)
    total = sum(s["num_samples"] for s in stats.values())
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=budget, initial=min(total, budget), unit=kind.unit, desc=f"{kind.command} {out_dir.name}")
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
            jobs = [(kind.build, kind.config, cfg.to_dict(), i, str(out_dir)) for i in todo]
            for s in (pool.imap_unordered(_build, jobs) if pool else map(_build, jobs)):
                s = _counted(s)
                stats[s["shard"]] = s
                total += s["num_samples"]
                manifest_from_stats(kind, out_dir, cfg, stats)
                if bar is not None:
                    bar.update(min(s["num_samples"], max(0, budget - bar.n)))
                    bar.set_postfix(shards=len(stats), **{label: sum(x[k] for x in stats.values())
                                                          for label, k in kind.progress})
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        if bar is not None:
            bar.close()
    return manifest_from_stats(kind, out_dir, cfg, stats)
