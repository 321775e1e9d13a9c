"""Memory slopes of the issue-13 scaling runs, from the JSON that ``bench_scaling.py`` wrote.

For every (arm, map size, agents, layout) with at least two episode counts, the slope of peak RSS
between the two largest E is expressed in episodes' worth of ``N x H x W`` float32 fields
(64 x 400 x 4 B = 100 KiB on 20x20 with 64 agents), and the largest E that fits a memory budget is
extrapolated from it. A sweep's E counts episode-settings (episodes x settings, each its own
rollout). For a PxD layout the RSS is the largest process's, which holds E / P
episodes, so its slope per episode of the job is multiplied by P before it is converted.

    python experiments/scaling_memory.py experiments/results/scaling_*.json --budget-gib 24
"""

from __future__ import annotations

import argparse
import collections
import json


def slopes(rows, budget_mib):
    groups = collections.defaultdict(dict)
    for r in rows:
        if r.get("error"):
            continue
        # a sweep row holds episodes x settings rollouts: count those, so its slope compares with the rest
        groups[(r["arm"], r["size"], r["agents"], r["layout"])][r["episodes"] * r.get("settings", 1)] = r["rss_MiB"]
    out = []
    for (arm, size, n, layout), by_e in sorted(groups.items()):
        if len(by_e) < 2:
            continue
        (e1, m1), (e2, m2) = sorted(by_e.items())[-2:]
        procs = int(layout.split("x")[0])
        per_proc = (m2 - m1) / (e2 - e1)  # MiB per episode of the job, in the largest process
        field_mib = n * size * size * 4 / 2**20
        fixed = m2 - per_proc * e2
        fits = int((budget_mib - procs * fixed) / (per_proc * procs)) if per_proc > 0 else None
        out.append(dict(arm=arm, size=size, agents=n, layout=layout, e1=e1, e2=e2, rss1=m1, rss2=m2,
                        mib_per_episode=per_proc * procs, fields_per_episode=per_proc * procs / field_mib,
                        fixed_mib=fixed, largest_fit=fits))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("--budget-gib", type=float, default=24.0)
    a = ap.parse_args(argv)
    if a.budget_gib <= 0:
        ap.error("--budget-gib must be > 0")
    rows = [r for f in a.files for r in json.load(open(f))["rows"]]
    print(f"| arm | size | N | layout | E pair | peak RSS MiB | MiB / episode | N x H x W fields / episode "
          f"| fixed MiB | largest E in {a.budget_gib:g} GiB |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for s in slopes(rows, a.budget_gib * 1024):
        print(f"| {s['arm']} | {s['size']}x{s['size']} | {s['agents']} | {s['layout']} | {s['e1']} -> {s['e2']} "
              f"| {s['rss1']:.0f} -> {s['rss2']:.0f} | {s['mib_per_episode']:.3f} | {s['fields_per_episode']:.1f} "
              f"| {s['fixed_mib']:.0f} | {s['largest_fit']:,} |")


if __name__ == "__main__":
    main()
