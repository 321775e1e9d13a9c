"""Validation cross-entropy and accuracy of MAPF-GPT checkpoints on one held-out set, paired.

Every checkpoint is scored on the *same* samples, so each row's difference against the baseline (the
first ``--checkpoint``) is a paired one: mean per-sample difference in CE and in accuracy, with a 95% CI.
Samples of one trajectory are correlated, so the CI is by batch means over blocks of ``--block``
consecutive samples (the set is written trajectory by trajectory), not over single samples, which would
make it too narrow.

    python experiments/eval/val_loss.py --val-dir data/val \
        --checkpoint 2l64=checkpoints/mapf-gpt-2l64-cpu.msgpack \
        --checkpoint other=runs/other/policy.msgpack

``--checkpoint NAME=PATH``. ``--dtype float32`` (default) is what the model cards quote. ``--json OUT``
also writes the rows (atomically).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from steam_jax import report
from steam_jax._io import atomic_write_json
from steam_jax.policies.mapf_gpt.checkpoint import load_checkpoint
from steam_jax.train.data import load_dataset
from steam_jax.train.trainer import per_sample_loss

FORMAT = "steam_jax.val_loss/1"


def parse_checkpoint(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise ValueError(f"--checkpoint {text!r}: expected NAME=PATH")
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"--checkpoint {text!r}: no file {p}")
    return name, p


def block_ci(values: np.ndarray, block: int) -> tuple[float, float]:
    """Mean of ``values`` and the 95% half-width from the means of consecutive blocks (batch means;
    a trailing partial block is dropped from the spread, never from the mean). 0 with fewer than 2 blocks."""
    v = np.asarray(values, np.float64)
    if v.size == 0:
        raise ValueError("block_ci: no values")
    k = v.size // block
    if k < 2:
        return float(v.mean()), 0.0
    means = v[:k * block].reshape(k, block).mean(axis=1)
    return float(v.mean()), float(1.96 * means.std(ddof=1) / math.sqrt(k))


def score(rows: dict, names: list[str], block: int) -> list[dict]:
    """Rows ``{name: (nll, correct)}`` -> table rows with the paired difference against ``names[0]``."""
    base_nll, base_ok = rows[names[0]]
    out = []
    for name in names:
        nll, ok = rows[name]
        r = {"name": name, "samples": int(nll.size), "CE": float(nll.mean()), "acc": float(ok.mean())}
        if name != names[0]:
            r["dCE"] = block_ci(nll - base_nll, block)
            r["dacc"] = block_ci(ok.astype(np.float64) - base_ok.astype(np.float64), block)
        out.append(r)
    return out


def render(table: list[dict], block: int) -> str:
    base = table[0]["name"]
    head = ["checkpoint", "samples", "CE", "accuracy", f"CE − {base} (paired)", f"accuracy − {base} (paired)"]
    body = [[r["name"], f"{r['samples']:,}", f"{r['CE']:.4f}", f"{r['acc']:.4f}",
             *((report.MISSING, report.MISSING) if "dCE" not in r else (report.format_diff(r["dCE"], 4), report.format_diff(r["dacc"], 4)))]
            for r in table]
    return report.markdown_table(head, body) + f"\n\n95% CIs by batch means over blocks of {block} consecutive samples."


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--val-dir", required=True, help="a dataset written by `steam-jax data` (manifest + shards)")
    ap.add_argument("--checkpoint", action="append", required=True, help="NAME=PATH; the first is the baseline")
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--max-samples", type=int, default=None, help="score only the first N samples")
    ap.add_argument("--block", type=int, default=256, help="block length for the batch-means CI")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--json", default=None, help="also write the rows here")
    a = ap.parse_args(argv)
    cks = [parse_checkpoint(c) for c in a.checkpoint]
    names = [n for n, _ in cks]
    if len(set(names)) != len(names):
        raise ValueError(f"--checkpoint names repeat: {names}")
    if a.block < 1 or a.batch < 1:
        raise ValueError("--block and --batch must be >= 1")
    if a.max_samples is not None and a.max_samples < 1:
        raise ValueError("--max-samples must be >= 1")
    loaded = {n: load_checkpoint(p) for n, p in cks}  # every file is checked before any scoring
    tokens, labels, _ = load_dataset(a.val_dir, max_samples=a.max_samples)
    if len(labels) == 0:
        raise ValueError(f"{a.val_dir}: no samples")
    rows = {}
    for name, (cfg, params) in loaded.items():
        t0 = time.time()
        rows[name] = per_sample_loss(cfg, params, tokens, labels, dtype=a.dtype, batch=a.batch)
        print(f"[{name}] {len(labels)} samples in {time.time() - t0:.1f} s", flush=True)
    table = score(rows, names, a.block)
    print(render(table, a.block))
    if a.json:
        atomic_write_json(a.json, {"format": FORMAT, "val_dir": str(a.val_dir), "dtype": a.dtype,
                                   "block": a.block, "checkpoints": {n: str(p) for n, p in cks}, "rows": table})
    return table


if __name__ == "__main__":
    main()
