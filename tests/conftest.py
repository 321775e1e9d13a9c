"""Shared fixtures. Tests read the public benchmark files from ../shared when present (never copied)."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# The suite is compile-bound: ~60 % of its wall time is XLA:CPU compiling small programs, ~15 % tracing
# and lowering them. Two settings, made before jax starts its backend and inherited by the scripts that
# tests start as subprocesses:
# - TEST_XLA_FLAGS: XLA:CPU's classic fusion emitters instead of the MLIR ones, and LLVM at O1 without
#   its expensive passes. A STEAM + CS-PIBT rollout compiles ~2.3x faster (24.7 s -> 10.8 s here) and
#   computes bit-identical values (test_test_settings.py, in the slow tier, checks rollouts and
#   MAPF-GPT / PRIMAL2 logits byte for byte against default flags). O0 compiles faster still but rounds some floats differently
#   (1 ulp in MAPF-GPT's logits), so the suite would no longer test what users run. LLVM codegen in
#   one piece (split count 1) instead of parallel parts: ~10 % less CPU per compile, and the two
#   workers already keep both cores busy (experiments/results/test_suite.md).
# - a persistent compilation cache shared by the xdist workers and subprocesses: one module's programs
#   are sometimes another's (the same rollout at the same shapes).
# Benchmarks never run under these settings. STEAM_JAX_TEST_DEFAULT_XLA=1 runs the suite without them.
TEST_XLA_FLAGS = ("--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=1 "
                  "--xla_llvm_disable_expensive_passes=true --xla_cpu_parallel_codegen_split_count=1")
SUITE_SETTINGS = os.environ.get("STEAM_JAX_TEST_DEFAULT_XLA") != "1"
if SUITE_SETTINGS:
    if TEST_XLA_FLAGS not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + TEST_XLA_FLAGS).strip()
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(REPO / ".pytest_cache" / "jax-compile"))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402
import pytest  # noqa: E402

# Exact float32 matmuls everywhere in tests (logit parity with torch needs it; harmless elsewhere).
jax.config.update("jax_default_matmul_precision", "highest")

SHARED = Path(os.environ.get("STEAM_JAX_SHARED", REPO.parent / "shared"))
BENCHMARK_MAPS = SHARED / "benchmark-maps"


def host_devices_env(n: int) -> dict:
    """The environment for a subprocess that needs ``n`` host CPU devices: the suite's XLA flags kept
    (a plain ``XLA_FLAGS=...`` would drop them and compile at the slower default settings)."""
    flags = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n}").strip()
    return dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")


def write_tiny_dataset(path, n=40, seed=0):
    """A tiny dataset dir (manifest + one shard): random tokens whose label is a function of token 130
    (learnable). Returns ``(tokens, labels)``."""
    import json

    import numpy as np

    from steam_jax.train import data as D

    rng = np.random.default_rng(seed)
    tok = rng.integers(0, 67, (n, 256)).astype(np.int8)
    lab = (tok[:, 130].astype(np.int64) % 5).astype(np.int8)
    path.mkdir(parents=True, exist_ok=True)
    np.savez(path / "shard_00000.npz", tokens=tok, labels=lab,
             stats=np.asarray(json.dumps({"shard": 0, "num_samples": n, "instances": 1, "solved": 1,
                                          "unsolved": 0, "invalid": 0, "maps": ["x"],
                                          "label_counts": np.bincount(lab, minlength=5).tolist()})))
    D.write_manifest(path, D.DataConfig(), {0: D.read_shard_stats(path / "shard_00000.npz")})
    return tok, lab


def load_experiment(rel: str, name: str):
    """Import a script under experiments/ (not a package) as module ``name``, registered in
    ``sys.modules`` so dataclasses and pickling inside it resolve. Its folder goes on ``sys.path``,
    as when the script runs, so the sibling modules it imports by name (``_timing``, ...) resolve."""
    import importlib.util
    import sys

    path = REPO / "experiments" / rel
    if str(path.parent) not in sys.path:
        sys.path.insert(0, str(path.parent))
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


class Killed(Exception):
    """A run killed part-way (tests of resuming)."""


def killed_after_first_chunk(fn):
    """``fn`` (an evaluation that takes ``on_chunk``) as if its process died just after saving its
    first chunk."""
    def run(*a, on_chunk, **kw):
        def once(new):
            on_chunk(new)
            raise Killed
        return fn(*a, on_chunk=once, **kw)
    return run


def counting_done(fn, seen: list):
    """``fn`` (an evaluation that takes ``done``) appending how many finished episodes it was given."""
    def run(*a, done, **kw):
        seen.append(len(done))
        return fn(*a, done=done, **kw)
    return run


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


def assert_refused(parse, argv, message: str, capsys) -> None:
    """``parse(argv)`` (a script's argument parser) exits with ``message`` on stderr."""
    with pytest.raises(SystemExit):
        parse(argv)
    assert message in capsys.readouterr().err
