"""Shared pieces of the prepared GPU-run scripts (``gpu_train.py``, ``gpu_train_primal2.py``): the run
directory's layout, timed stages, a data-generation process that runs beside training and is always
stopped, the data it has made, the median step time and the closing summary."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def run_dirs(out) -> tuple[Path, Path, Path, Path]:
    """The run directory ``out`` (made if missing) and its ``data_train``, ``data_val`` and ``train``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return out, out / "data_train", out / "data_val", out / "train"


@contextlib.contextmanager
def timed(timings: dict, key: str):
    """``timings[key]``: the block's wall seconds (0.1 s), once it ends without an error."""
    t0 = time.time()
    yield
    timings[key] = round(time.time() - t0, 1)


def median_step_s(log_path) -> float | None:
    """The median ``step_s`` of a train log's rows after the first one (which includes compilation)."""
    rows = [json.loads(x) for x in Path(log_path).read_text().splitlines() if x.strip()]
    step_s = sorted([r["step_s"] for r in rows if r.get("kind") == "train"][1:])
    return float(step_s[len(step_s) // 2]) if step_s else None


def write_summary(out, result: dict) -> int:
    """``out/summary.json``, then the ``result["eval"]`` cells' CSR / ISR table and a one-line JSON
    digest on stdout; returns 0 (the script's exit code)."""
    from steam_jax import report
    from steam_jax._io import atomic_write_json

    atomic_write_json(Path(out) / "summary.json", result)
    print(report.markdown_table(["cell", "episodes", "CSR", "ISR"],
                                ([k, v["episodes"], report.format_value("CSR", v["CSR"]), report.format_value("ISR", v["ISR"])]
                                 for k, v in result["eval"].items())))
    print(json.dumps({k: result[k] for k in ("device", "train_samples_available", "s_per_step_median", "timings")}))
    return 0


def num_samples(data_dir) -> int:
    """Samples a (growing) dataset's manifest counts; 0 before its first shard."""
    p = Path(data_dir) / "manifest.json"
    return json.loads(p.read_text())["num_samples"] if p.is_file() else 0


@contextlib.contextmanager
def data_beside(cmd, data_dir, log_path, *, min_samples: int, at_least: int | None = None, timings: dict | None = None):
    """Start ``cmd`` (a ``steam_jax.cli`` data command writing ``data_dir``) in its own process group,
    wait until ``data_dir`` holds ``min_samples`` (or the process ends), yield, and stop the whole
    group on the way out (it keeps generating while the body trains). SystemExit, naming the log,
    when there are fewer than ``at_least`` (default ``min_samples``) samples by then. ``timings``:
    the wait's seconds go to ``timings["data_wait_s"]``."""
    t0 = time.time()
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    with open(log_path, "ab") as log:
        proc = subprocess.Popen([sys.executable, "-m", "steam_jax.cli", *cmd], stdout=log, stderr=subprocess.STDOUT,
                                cwd=str(REPO), env=env, start_new_session=True)  # its own group: stopped as one
        try:
            while num_samples(data_dir) < min_samples and proc.poll() is None:
                time.sleep(2.0)
            if num_samples(data_dir) < (min_samples if at_least is None else at_least):
                raise SystemExit(f"data generation stopped (rc {proc.poll()}) with {num_samples(data_dir)} samples; "
                                 f"see {log_path}")
            if timings is not None:
                timings["data_wait_s"] = round(time.time() - t0, 1)
            yield proc
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)  # the data process and its workers
                proc.wait(timeout=60)
