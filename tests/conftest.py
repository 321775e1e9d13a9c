"""Shared fixtures. Tests read the public benchmark files from ../shared when present (never copied)."""

from __future__ import annotations

import os
from pathlib import Path

import jax
import pytest

# Exact float32 matmuls everywhere in tests (logit parity with torch needs it; harmless elsewhere).
jax.config.update("jax_default_matmul_precision", "highest")

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("STEAM_JAX_SHARED", REPO.parent / "shared"))
BENCHMARK_MAPS = SHARED / "benchmark-maps"


@pytest.fixture(scope="session")
def benchmark_dir() -> Path:
    if not BENCHMARK_MAPS.is_dir():
        pytest.skip(f"benchmark maps not found at {BENCHMARK_MAPS} (set STEAM_JAX_SHARED)")
    return BENCHMARK_MAPS
