"""Paired closed-loop comparison of PRIMAL2 checkpoints on the protocol's dense mazes.

Every checkpoint plays the same episodes with the same keys: ``primal2_protocol.cell_specs``
(PRIMAL2 mazes, w = 40, map seeds 1000 + e, or ``--first-seed S``: S + e), ``finish``, soft collisions, 256 steps, argmax, no
STEAM. The table gives CSR / ISR per checkpoint and agent count, and the paired difference of each
checkpoint against the first one (mean +- 95% CI over episodes). Used to decide whether a training
change helps closed-loop success (``docs/primal2.md``, "On-policy recovery data").

    python experiments/studies/primal2_compare.py A.msgpack B.msgpack C.msgpack --agents 32:16,64:8 --out cmp.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "paper"))

import primal2_protocol as P  # noqa: E402

from steam_jax import evaluation, report, resumable  # noqa: E402
from steam_jax.env import EnvConfig  # noqa: E402
from steam_jax.eval_plan import Arm, EvalPlan  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", help="PRIMAL2 policy.msgpack files; the first is the reference")
    ap.add_argument("--agents", default="32:16,64:8", help="agent count:episodes pairs")
    ap.add_argument("--max-steps", type=int, default=P.MAX_STEPS)
    ap.add_argument("--first-seed", type=int, default=P.MAZE_FIRST_SEED,
                    help="map seed of the first maze (default: the protocol's, %(default)s); a selection "
                         "set apart from the benchmark cells uses another range, e.g. 500000")
    ap.add_argument("--dtype", default="bfloat16", choices=["float32", "bfloat16"])
    ap.add_argument("--out", default=None, help="write the per-episode metrics here (JSON)")
    args = ap.parse_args(argv)
    cells = P.parse_agent_cells(args.agents)
    for c in args.checkpoints:
        if not Path(c).is_file():
            raise SystemExit(f"no such checkpoint: {c}")
    cfg = EnvConfig("soft", "finish", args.max_steps, 5)
    res = {}
    for ck in args.checkpoints:
        arm = Arm("primal2", "primal2", checkpoint=ck, dtype=args.dtype)
        for n, e in cells:
            t0 = time.time()
            specs = P.cell_specs("dense_mazes", n, e, args.first_seed)
            recs = evaluation.evaluate(EvalPlan(cfg, specs, (arm,), chunk_size=e), progress=False)
            res[(ck, n)] = recs
            s = evaluation.summarize(recs, keys=("CSR", "ISR"))[0]
            print(f"{ck} N={n}: CSR {s['CSR'][0]:.3f} ISR {s['ISR'][0]:.3f} ({time.time() - t0:.0f} s)", flush=True)
    ref = args.checkpoints[0]
    body = []
    for ck in args.checkpoints:
        for n, e in cells:
            s = evaluation.summarize(res[(ck, n)], keys=("CSR", "ISR"))[0]
            csr, isr = s["CSR"], s["ISR"]
            if ck == ref:
                d = report.MISSING, report.MISSING
            else:
                p = evaluation.paired_differences(res[(ck, n)], res[(ref, n)], ("CSR", "ISR"))
                d = tuple(report.format_diff(p[k], sep="±") for k in ("CSR", "ISR"))
            body.append([f"`{Path(ck).parent.name}/{Path(ck).name}`", n, e, report.format_value("CSR", csr),
                         report.format_value("ISR", isr), *d])
    print(report.markdown_table(["checkpoint", "agents", "episodes", "CSR", "ISR", "CSR - first (paired)",
                                 "ISR - first (paired)"], body))
    if args.out:
        evaluation.write_json_atomic(args.out, {
            "first_seed": args.first_seed,
            "checkpoints": [{"path": c, "sha256": resumable.file_digest(c)} for c in args.checkpoints],
            "cells": [{"checkpoint": c, "num_agents": n,
                       "episodes": [{k: r["metrics"][k] for k in ("CSR", "ISR")} for r in res[(c, n)]]} for c in args.checkpoints
                      for n, _ in cells]})
    return 0


if __name__ == "__main__":
    sys.exit(main())
