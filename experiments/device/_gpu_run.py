"""Shared pieces of the prepared GPU-run scripts (``gpu_train.py``, ``gpu_train_primal2.py``):
a data-generation process that runs beside training and is always stopped, and the data it has made."""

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


def num_samples(data_dir) -> int:
    """Samples a (growing) dataset's manifest counts; 0 before its first shard."""
    p = Path(data_dir) / "manifest.json"
    return json.loads(p.read_text())["num_samples"] if p.is_file() else 0


@contextlib.contextmanager
def data_beside(cmd, data_dir, log_path, *, min_samples: int, at_least: int | None = None):
    """Start ``cmd`` (a ``steam_jax.cli`` data command writing ``data_dir``) in its own process group,
    wait until ``data_dir`` holds ``min_samples`` (or the process ends), yield, and stop the whole
    group on the way out (it keeps generating while the body trains). SystemExit, naming the log,
    when there are fewer than ``at_least`` (default ``min_samples``) samples by then."""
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
            yield proc
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)  # the data process and its workers
                proc.wait(timeout=60)
