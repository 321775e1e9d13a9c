"""Atomic file writes: a file is complete or absent, never half-written (results, shards, checkpoints)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Callable, IO


def atomic_write(path, write: Callable[[IO[bytes]], None]) -> Path:
    """Call ``write(f)`` on a temporary file beside ``path``, fsync, then ``os.replace`` it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files
        os.replace(tmp, path)  # atomic on POSIX: readers see the old file or the new one
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_bytes(path, data: bytes) -> Path:
    return atomic_write(path, lambda f: f.write(data))


def atomic_write_json(path, obj, indent: int = 1) -> Path:
    # Serialise first, so an unserialisable object never touches the file system.
    return atomic_write_bytes(path, json.dumps(obj, indent=indent).encode())


def check_writable(path, *, directory: bool = False, what: str = "--out") -> Path:
    """Fail fast, before any compute, when ``path`` cannot be written: ``ValueError`` naming it.

    ``directory=False``: ``path`` is a file to be (re)written; ``directory=True``: a directory that
    will hold files. Missing parent directories are fine when the nearest existing one is writable
    (they are created by the writer). Writability is probed by creating and removing a temporary file
    (``os.access`` says yes to root even on read-only mounts), so nothing is left behind.
    """
    path = Path(path)
    if directory:
        if path.exists() and not path.is_dir():
            raise ValueError(f"{what} {path} exists and is not a directory")
        probe = path
    else:
        if path.is_dir():
            raise ValueError(f"{what} {path} is a directory; give a file path")
        probe = path.parent
    while not probe.exists():  # nearest existing ancestor
        probe = probe.parent
    if not probe.is_dir():
        raise ValueError(f"{what} {path}: {probe} is not a directory")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".steam-jax-probe.", dir=probe)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise ValueError(f"{what} {path}: cannot write in {probe} ({e.strerror or e})") from None
    return path


def read_tagged_msgpack(path, *, fmt: str, version: int, kind: str, noun: str, required=(),
                        error: type[Exception] = ValueError, sniff: Callable[[Path, bytes], str | None] | None = None,
                        foreign: dict[str, str] | None = None) -> dict:
    """Decode a msgpack file written as ``{"format": fmt, "version": version, ...}`` and check its header.

    Every project checkpoint (policy weights, training states) goes through here, so they fail alike:
    ``error`` naming the file for a missing file (``"{noun} PATH does not exist"``), undecodable bytes
    (``"PATH is corrupt or not a {kind} (msgpack decode failed: ...)"``), another format tag, another version, or
    a missing top-level key in ``required``. ``sniff(path, raw)`` may return a hint string (or raise)
    to recognise a foreign file (a PyTorch or TensorFlow checkpoint); ``foreign`` maps other project
    format tags to the message for them (a MAPF-GPT file handed to the PRIMAL2 loader).
    """
    from flax import serialization  # here, so the atomic writers stay importable without flax

    path = Path(path)
    if not path.is_file():
        raise error(f"{noun} {path} does not exist")
    raw = path.read_bytes()
    hint = (sniff(path, raw) or "") if sniff is not None else ""
    try:
        payload = serialization.msgpack_restore(raw)
    except Exception as e:
        raise error(f"{path} is corrupt or not a {kind} (msgpack decode failed: {e}){hint}") from e
    tag = payload.get("format") if isinstance(payload, dict) else None
    if foreign and tag in foreign:
        raise error(f"{path} {foreign[tag]}")
    if tag != fmt:
        raise error(f"{path} is not a {kind} (format field {tag!r})")
    if payload.get("version") != version:
        raise error(f"{path}: unsupported {noun} version {payload.get('version')!r} (expected {version})")
    missing = [k for k in required if k not in payload]
    if missing:
        raise error(f"{path}: {noun} has no {', '.join(map(repr, missing))} entr{'y' if len(missing) == 1 else 'ies'}")
    return payload
