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


def load_experiment(rel: str, name: str):
    """Import a script under experiments/ (not a package) as module ``name``, registered in
    ``sys.modules`` so dataclasses and pickling inside it resolve."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location(name, REPO / "experiments" / rel)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def benchmark_dir() -> Path:
    if not BENCHMARK_MAPS.is_dir():
        pytest.skip(f"benchmark maps not found at {BENCHMARK_MAPS} (set STEAM_JAX_SHARED)")
    return BENCHMARK_MAPS


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """A MAPF-GPT checkpoint with RANDOM weights and a tiny shape (2 layers, 2 heads, 16 wide): it
    compiles in seconds, for tests of the plumbing (CLI, action modes), never of the model's skill."""
    from steam_jax.policies.mapf_gpt import GPTConfig, init_params, save_checkpoint

    cfg = GPTConfig(n_layer=2, n_head=2, n_embd=16)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.msgpack"
    return Path(save_checkpoint(path, cfg, init_params(cfg, jax.random.PRNGKey(0)), metadata={"source": "tests"}))


@pytest.fixture(scope="session")
def primal2_noisy_params():
    """Builder of PRIMAL2 params: the official init, every bias replaced by noise and the heads rescaled
    to column norm 10 (as the reference fixture does), so the logits spread and a dropped bias or a
    swapped gate shows in the outputs. A builder, so each module gets its own (mutable) copy."""
    def build():
        import numpy as np

        from steam_jax.policies.primal2 import network

        p = jax.tree_util.tree_map(np.asarray, network.init_params(jax.random.PRNGKey(0)))
        rng = np.random.default_rng(1)
        for layer in p.values():
            if "bias" in layer:
                layer["bias"] = rng.normal(0, 0.3, layer["bias"].shape).astype(np.float32)
        for head in ("policy", "value"):
            k = p[head]["kernel"]
            p[head]["kernel"] = (k * 10 / np.linalg.norm(k, axis=0, keepdims=True)).astype(np.float32)
        return p
    return build
