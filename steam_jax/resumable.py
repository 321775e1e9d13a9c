"""Resumable evaluation: a long ``steam-jax eval --out FILE`` (or ``--config --out-dir DIR``, or a
paper script) can be stopped and resumed; a run is keyed on its plan's record
(``eval_plan.plan_record``), and ``evaluation.evaluate(plan, run=...)`` keeps its finished work here.

While the run is going, ``FILE.partial`` (beside ``FILE``) holds every finished chunk::

    {"format": "steam-jax-partial-eval/1", "final": "FILE", "config": {...},
     "arms": {alias: [[label_index, spec_index, record], ...]}}

It is rewritten atomically after every chunk (``_io.atomic_write_json``: complete or absent, even if
the process is killed), and its name does not end in ``.json``, so neither a reader of ``FILE`` nor
pogema-toolbox's ``load_from_folder`` (which globs ``*.json``) can take it for results. ``FILE`` itself
is written only when every arm is complete, then ``FILE.partial`` is removed.

``--resume`` continues from ``FILE.partial``: the stored config must equal the requested one (else a
``ValueError`` names every field that differs); finished episodes are not run again. Episode k's key
is ``fold_in(PRNGKey(seed), k)`` whatever the chunking, so the final file equals an uninterrupted
run's episode for episode (only the measured ``runtime`` fields differ). Without ``--resume`` an
existing ``FILE.partial`` is an error, so an interrupted run is never overwritten by accident.

``RunDir`` is the pogema-toolbox directory layout (``DIR/<alias>.json`` per arm, each complete or
absent, an arm in progress in its own ``DIR/<alias>.json.partial``); ``DIR/config_fingerprint.json``
keeps the plan's record, so a directory of another plan is refused naming the fields, and a finished
arm is read back on ``--resume``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

from steam_jax._io import atomic_write_json

FORMAT = "steam-jax-partial-eval/1"
SUFFIX = ".partial"


def partial_path(out) -> Path:
    return Path(str(out) + SUFFIX)


def file_digest(path) -> str:
    """sha256 of a file's bytes (so a checkpoint replaced under the same name is a config change)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def text_digest(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def jsonable(obj) -> Any:
    """Dataclasses -> dicts, tuples -> lists, recursively: the form the config is stored (and compared) in."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    return obj


def _flatten(obj, prefix: str = "") -> dict[str, Any]:
    if isinstance(obj, dict):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out or {prefix: {}}
    if isinstance(obj, list) and any(isinstance(v, (dict, list)) for v in obj):
        out = {}
        for i, v in enumerate(obj):
            out.update(_flatten(v, f"{prefix}[{i}]"))
        return out or {prefix: []}
    return {prefix: obj}


_ABSENT = object()


def config_diff(stored: dict, requested: dict) -> list[str]:
    """Human-readable differences, one per flattened field: 'field: stored X, requested Y'."""
    a, b = _flatten(jsonable(stored)), _flatten(jsonable(requested))
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k, _ABSENT), b.get(k, _ABSENT)
        if x != y:
            out.append(f"{k}: stored {_short(x)}, requested {_short(y)}")
    return out


def _short(v) -> str:
    if v is _ABSENT:
        return "absent"
    s = json.dumps(v) if not isinstance(v, str) else repr(v)
    return s if len(s) <= 80 else s[:77] + "..."


class PartialRun:
    """The finished chunks of one evaluation bound for ``out`` (see the module docstring)."""

    def __init__(self, out, config: dict, arms: dict[str, dict] | None = None, wrap=None):
        self.out = Path(out)
        self.path = partial_path(out)
        self.config = jsonable(config)
        self.arms: dict[str, dict[tuple[int, int], dict]] = arms or {}
        self.wrap = wrap  # records -> the complete file's content (None: the records themselves)

    @classmethod
    def open(cls, out, config: dict, *, resume: bool, wrap=None) -> "PartialRun":
        """Start (or, with ``resume``, continue) a run. Raises ``ValueError`` before any compute when
        a partial file exists without ``resume``, is unreadable, or holds another config.
        ``wrap(records)``: what ``finish`` writes to ``out`` (default the records, pogema-toolbox's layout)."""
        path = partial_path(out)
        if not path.exists():
            return cls(out, config, wrap=wrap)
        if not resume:
            raise ValueError(
                f"{path} holds the finished chunks of an interrupted run for {out}; pass --resume to "
                f"continue it, or delete {path} to start over"
            )
        try:
            with open(path) as f:
                data = json.load(f)
        except (OSError, json.JSONDecodeError) as e:  # written atomically, so this is outside damage
            raise ValueError(f"{path} is unreadable ({e}); delete it to start over") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise ValueError(f"{path} is not a steam-jax partial evaluation ({FORMAT}); delete it to start over")
        diff = config_diff(data["config"], config)
        if diff:
            raise ValueError(
                f"--resume: {path} was written by another evaluation; it differs in "
                + "; ".join(diff)
                + f". Rerun with the stored settings, or delete {path} to start over"
            )
        arms = {alias: {(int(li), int(k)): rec for li, k, rec in rows} for alias, rows in data["arms"].items()}
        return cls(out, data["config"], arms, wrap=wrap)

    @property
    def num_done(self) -> int:
        return sum(len(v) for v in self.arms.values())

    def done(self, alias: str) -> dict[tuple[int, int], dict]:
        return dict(self.arms.get(alias, {}))

    def add(self, alias: str, new: dict[tuple[int, int], dict]) -> None:
        """Record a finished chunk and rewrite the partial file atomically."""
        self.arms.setdefault(alias, {}).update(new)
        self._write()

    def drop(self, alias: str) -> None:
        """Forget an arm whose records the caller has written elsewhere (a results file that grows arm
        by arm); the partial file is rewritten, or removed once no arm is left."""
        self.arms.pop(alias, None)
        if self.arms:
            self._write()
        elif self.path.exists():
            os.unlink(self.path)

    def _write(self) -> None:
        payload = {
            "format": FORMAT,
            "final": self.out.name,
            "config": self.config,
            "arms": {a: [[li, k, rec] for (li, k), rec in sorted(recs.items())] for a, recs in self.arms.items()},
        }
        atomic_write_json(self.path, payload, indent=None)

    def finished(self, alias: str) -> list[dict] | None:
        """An arm complete on its own (never, in one results file: it is written when all are)."""
        return None

    def arm_done(self, alias: str, records: list[dict]) -> None:
        """An arm is complete; its records stay in the partial file until ``finish``."""

    def finish(self, results: list[dict]) -> None:
        """Write the complete results file (atomically), then drop the partial file."""
        atomic_write_json(self.out, results if self.wrap is None else self.wrap(results))
        if self.path.exists():
            os.unlink(self.path)


#: the plan record of a ``RunDir``
MANIFEST = "config_fingerprint.json"


def record_digest(config) -> str:
    """sha256 of a record's JSON form (sorted keys): its fingerprint."""
    return hashlib.sha256(json.dumps(jsonable(config), sort_keys=True).encode()).hexdigest()


class RunDir:
    """One complete-or-absent ``DIR/<alias>.json`` per arm (see the module docstring)."""

    def __init__(self, out_dir, config: dict, runs: dict[str, PartialRun], resume: bool):
        self.dir = Path(out_dir)
        self.config = jsonable(config)
        self.runs = runs
        self.resume = resume

    @classmethod
    def open(cls, out_dir, config: dict, *, resume: bool, source=None) -> "RunDir":
        """Check ``DIR`` before any compute (ValueError): a manifest of another plan, naming every
        field that differs, or an arm's partial file without ``resume``; then write the manifest
        (``source``: the config file the plan came from, for the reader)."""
        out_dir = Path(out_dir)
        marker = out_dir / MANIFEST
        if marker.exists():
            try:
                stored = json.loads(marker.read_text()).get("plan")
            except (OSError, json.JSONDecodeError, AttributeError) as e:
                raise ValueError(f"{marker} is unreadable ({e}); choose a new --out-dir") from None
            diff = ["the stored record predates plan records"] if stored is None else config_diff(stored, config)
            if diff:
                raise ValueError(f"output directory {out_dir} holds results of another config; it differs in "
                                 + "; ".join(diff[:8]) + (f"; and {len(diff) - 8} more" if len(diff) > 8 else "")
                                 + ". Choose a new --out-dir")
        config = jsonable(config)
        runs = {a["alias"]: PartialRun.open(out_dir / f"{a['alias']}.json", config, resume=resume) for a in config["arms"]}
        out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(marker, {"fingerprint": record_digest(config), "plan": config,
                                   **({"config": str(Path(source).resolve())} if source is not None else {})})
        return cls(out_dir, config, runs, resume)

    def finished(self, alias: str) -> list[dict] | None:
        """With ``resume``: the records of an arm whose file is complete (under this plan: the manifest)."""
        run = self.runs[alias]
        if self.resume and run.out.exists() and not run.path.exists():
            with open(run.out) as f:
                return json.load(f)
        return None

    def done(self, alias: str) -> dict[tuple[int, int], dict]:
        return self.runs[alias].done(alias)

    def add(self, alias: str, new: dict[tuple[int, int], dict]) -> None:
        self.runs[alias].add(alias, new)

    def arm_done(self, alias: str, records: list[dict]) -> None:
        """Write ``DIR/<alias>.json`` (atomically) and drop the arm's partial file."""
        self.runs[alias].finish(records)

    def finish(self, results: list[dict]) -> None:
        """Every arm is written already."""
