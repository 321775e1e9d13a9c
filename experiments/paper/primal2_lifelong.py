"""PRIMAL2 lifelong (``on_target='restart'``) throughput, alone and +STEAM, resumable per cell.

PRIMAL2 was trained lifelong: an agent that reaches its goal gets the next one. This script measures
that setting on the protocol's maps (``primal2_protocol.cell_specs``):

* ``dense_mazes``: PRIMAL2 mazes, w = 40, map seeds 1000 + e;
* ``warehouse``: ``wfi_warehouse``.

The agent counts are ``--agents-mazes`` (32, 64, the one-shot target counts) and
``--agents-warehouse`` (64, 128). Every cell runs ``--max-steps`` 256 steps with soft collisions and
argmax actions.

Throughput is pogema's ``avg_throughput``: goal arrivals over steps, summed over agents. Each goal
sequence is the task's, drawn from the episode seed. Both arms play the same episodes with the same
keys (``evaluation.evaluate``), so the STEAM column comes with a paired difference. Each (set, agents,
arm) cell is one plan, run and resumed as in ``primal2_protocol`` (``run_jobs``): a finished cell is one
entry of ``--out`` with its plan record, written atomically; a rerun resumes, and a stored cell of
another plan is refused.

    python experiments/paper/primal2_lifelong.py --episodes 8
    python experiments/paper/primal2_lifelong.py --policy greedy --episodes 1 --agents-mazes 4 --sets dense_mazes --out lifelong.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import primal2_protocol as P  # noqa: E402

from steam_jax import evaluation, report  # noqa: E402
from steam_jax.env import EnvConfig  # noqa: E402

ARMS = [("", False), ("+STEAM", True)]
KEYS = ("avg_throughput", "primal2_reward", "runtime_per_step")


def table(cells, sets, policy: str) -> str:
    lines = []
    head = ["agents", "episodes", "throughput alone", "throughput +STEAM", "+STEAM - alone (paired)", "reward alone",
            "reward +STEAM", "runtime/step ms alone / +STEAM"]
    fmt = lambda mc, d=3: report.format_mean_ci(mc, d, "±")  # noqa: E731
    for s in sets:
        counts = sorted({c["num_agents"] for c in cells if c["set"] == s})
        if not counts:
            continue
        body = []
        for n in counts:
            by = {c["algorithm"]: c["records"] for c in cells if c["set"] == s and c["num_agents"] == n}
            a, b = by.get(policy), by.get(policy + "+STEAM")
            if a is None:
                continue
            sa = evaluation.summarize(a, keys=KEYS)[0]
            if b is not None:
                sb = evaluation.summarize(b, keys=KEYS)[0]
                d = evaluation.paired_differences(b, a, ("avg_throughput",))["avg_throughput"]
                body.append([n, len(a), fmt(sa["avg_throughput"]), fmt(sb["avg_throughput"]), report.format_diff(d, sep="±"),
                             fmt(sa["primal2_reward"], 1), fmt(sb["primal2_reward"], 1),
                             f"{1e3 * sa['runtime_per_step'][0]:.1f} / {1e3 * sb['runtime_per_step'][0]:.1f}"])
            else:
                body.append([n, len(a), fmt(sa["avg_throughput"]), report.MISSING, report.MISSING, fmt(sa["primal2_reward"], 1),
                             report.MISSING, f"{1e3 * sa['runtime_per_step'][0]:.1f} / {report.MISSING}"])
        recs = [r for c in cells if c["set"] == s for r in c["records"]]
        lines += [f"### {s} (lifelong, restart)", "", report.markdown_table(head, body), *report.steam_warnings(recs), ""]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    P.add_common_args(ap, chunk_size=8, out=str(HERE / "results" / "primal2_lifelong.json"))
    ap.add_argument("--agents-mazes", default="32,64")
    ap.add_argument("--agents-warehouse", default="64,128")
    args = ap.parse_args(argv)
    sets = P.check_common_args(args)
    agents = {"dense_mazes": P.parse_counts(args.agents_mazes, "--agents-mazes"),
              "warehouse": P.parse_counts(args.agents_warehouse, "--agents-warehouse")}
    cfg = EnvConfig("soft", "restart", args.max_steps, 5)
    jobs = [(s, n, args.policy + suffix, steam_on, None) for s in sets for n in agents[s] for suffix, steam_on in ARMS]

    def report_cell(cell):
        row = evaluation.summarize(cell["records"], keys=KEYS)[0]
        print(f"[{cell['set']}-{cell['num_agents']}] {cell['algorithm']}: throughput {row['avg_throughput'][0]:.3f}"
              f"±{row['avg_throughput'][1]:.3f} ({cell['wall_s']:.0f} s)", flush=True)

    cells, missing = P.run_jobs(args, cfg, jobs, Path(args.out), report_cell)
    text = (f"PRIMAL2 lifelong throughput, policy `{args.policy}`"
            + P.checkpoint_line(P._checkpoint_for(args.policy, args.checkpoint))
            + f", {args.episodes} episodes per cell, restart, soft collisions, {args.max_steps} steps, same "
            "episodes and keys in both arms; ± = 95% CI.\n\n" + table(cells, sets, args.policy))
    P.write_tables(text, missing, args.md)


if __name__ == "__main__":
    main()
