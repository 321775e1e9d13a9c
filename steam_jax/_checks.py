"""Field checks of frozen dataclass configs, run in ``__post_init__`` (host side, before any jit).

Each check names the config class and the first failing field (``TrainConfig.lr must be > 0, got 0.0``),
so every config words the same rule the same way. ``not value >= low`` style comparisons also refuse
NaN.
"""

from __future__ import annotations

from typing import Sequence


def _name(cfg, field: str) -> str:
    return f"{type(cfg).__name__}.{field}"


def check_at_least(cfg, low, names: Sequence[str], *, integer: bool = False) -> None:
    """Every field of ``names`` is >= ``low`` (``integer``: and a Python int, not a bool)."""
    for k in names:
        v = getattr(cfg, k)
        if integer and (not isinstance(v, int) or isinstance(v, bool)):
            raise ValueError(f"{_name(cfg, k)} must be an int, got {v!r}")
        if not v >= low:
            raise ValueError(f"{_name(cfg, k)} must be >= {low}, got {v!r}")


def check_positive(cfg, names: Sequence[str]) -> None:
    """Every field of ``names`` is > 0."""
    for k in names:
        v = getattr(cfg, k)
        if not v > 0:
            raise ValueError(f"{_name(cfg, k)} must be > 0, got {v!r}")


def check_range(cfg, name: str, low, high, *, low_open: bool = False) -> None:
    """``low <= cfg.name <= high`` (``low_open``: ``low < cfg.name``)."""
    v = getattr(cfg, name)
    if not ((low < v) if low_open else (low <= v)) or not v <= high:
        raise ValueError(f"{_name(cfg, name)} must be in {'(' if low_open else '['}{low}, {high}], got {v!r}")


def check_span(cfg, lo: str, hi: str, low, high=None) -> None:
    """An inclusive range given as two fields: ``low <= cfg.lo <= cfg.hi`` (and ``<= high``)."""
    a, b = getattr(cfg, lo), getattr(cfg, hi)
    if not (low <= a <= b and (high is None or b <= high)):
        top = "" if high is None else f" <= {high}"
        raise ValueError(f"{type(cfg).__name__}: need {low} <= {lo} <= {hi}{top}, got {a}..{b}")


def check_choice(cfg, name: str, choices: Sequence) -> None:
    """``cfg.name`` is one of ``choices``."""
    v = getattr(cfg, name)
    if v not in choices:
        raise ValueError(f"{_name(cfg, name)} must be one of {tuple(choices)}, got {v!r}")


def counts(cfg, name: str, *, distinct_sorted: bool = False) -> tuple:
    """``cfg.name`` as a non-empty tuple of positive ints (``distinct_sorted``: each once, ascending),
    set on the frozen ``cfg`` and returned."""
    try:
        ints = [int(a) for a in getattr(cfg, name)]
    except (TypeError, ValueError):
        raise ValueError(f"{_name(cfg, name)} must be a sequence of counts, got {getattr(cfg, name)!r}") from None
    out = tuple(sorted(set(ints))) if distinct_sorted else tuple(ints)
    if not out or min(out) < 1:
        raise ValueError(f"{_name(cfg, name)} must be positive counts, got {out}")
    object.__setattr__(cfg, name, out)
    return out
