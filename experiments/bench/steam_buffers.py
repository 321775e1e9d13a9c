"""STEAM with its buffers sized to the problem ('auto') against the fixed defaults, on the densest
cells of the STEAM paper's Table I: what the fixed buffers drop, what processing everything costs
(CPU seconds, peak memory) and what it changes (ISR / CSR, paired on the same episodes and keys).

    python experiments/bench/steam_buffers.py --policy mapf-gpt --episodes 4
    python experiments/bench/steam_buffers.py --policy greedy --cells maze160 --episodes 2

Cells (``finish``, 256 steps, soft collisions, as the paper's PRIMAL2 protocol): ``maze160``, PRIMAL2
mazes of side 40 (43x43) with 160 agents (``experiments/paper/primal2_protocol.py``'s maps), and
``warehouse192``, the POGEMA ``wfi_warehouse`` with 192 agents. Arms (``--arms``): ``fixed``
(``_timing.STEAM_WORK``, the former defaults: K = 128, pair_group 4, 64 re-routes, 16 delays),
``auto`` (all four 'auto'), both keeping every re-route, and ``defaults`` (``SteamConfig()``: 'auto'
buffers and the re-route check). Each (cell, arm) runs in its own process, so its peak resident memory is its own. "rollout s" is the
records' wall ``runtime`` (after compiling); the process CPU seconds include the compile.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
from pathlib import Path

import _timing

REPO = Path(__file__).resolve().parents[2]
CELLS = {"maze160": ("dense_mazes", 160), "warehouse192": ("warehouse", 192)}
AUTO = dict(max_points="auto", pair_group="auto", max_rerouted="auto", max_delayed="auto")
STEPS = 256


def _child(a) -> None:
    import time

    import numpy as np

    sys.path.insert(0, str(REPO / "experiments" / "paper"))
    import primal2_protocol  # the protocol's maps

    from steam_jax import evaluation, steam
    from steam_jax.env import EnvConfig
    from steam_jax.policies.registry import make_policy

    set_name, n = CELLS[a.cell]
    env = EnvConfig("soft", "finish", STEPS, 5)
    specs = primal2_protocol.cell_specs(set_name, n, a.episodes)
    fields = _timing.steam_fields("defaults" if a.arm == "defaults" else "work") | (AUTO if a.arm == "auto" else {})
    cfg = steam.SteamConfig(episode_steps=STEPS, on_target="finish", **fields)
    pol = steam.wrap(make_policy(a.policy, max_episode_steps=STEPS), cfg)
    t0 = time.process_time()
    recs = evaluation.evaluate_policy(env, pol, pol.params, specs, algorithm=f"{a.policy}+steam-{a.arm}",
                                      chunk_size=a.chunk, progress=False)
    cpu = time.process_time() - t0
    keep = ("ISR", "CSR", *steam.COUNTERS)
    print(json.dumps({"cpu_s": cpu, "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      "runtime_s": float(np.sum([r["metrics"].get("runtime", 0.0) for r in recs])),
                      "sizes": cfg.sizes(n), "records": [{"env_grid_search": r["env_grid_search"],
                                                          "metrics": {k: r["metrics"][k] for k in keep}} for r in recs]}))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="mapf-gpt", help="registered policy (default: %(default)s)")
    ap.add_argument("--cells", default="maze160,warehouse192", help="comma-separated, of " + ", ".join(CELLS))
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--chunk", type=int, default=4, help="episodes per jitted batch")
    ap.add_argument("--arms", default="fixed,auto", help="comma-separated, of fixed, auto, defaults (SteamConfig()'s "
                    "own: 'auto' buffers and the re-route check); the first is the paired reference")
    _timing.add_child_flags(ap)
    a = _timing.parse_cells(ap, argv, CELLS, _child)
    if a is None:
        return 0
    cells = a.cells
    if a.episodes < 1 or a.chunk < 1:
        ap.error("--episodes and --chunk must be >= 1")
    arms = [x for x in a.arms.split(",") if x]
    if not arms or set(arms) - {"fixed", "auto", "defaults"} or len(set(arms)) < len(arms):
        ap.error(f"--arms takes distinct names of fixed, auto, defaults; got {a.arms!r}")

    from steam_jax import evaluation, report

    print(_timing.provenance("steam_buffers", f"policy {a.policy}; {a.episodes} episodes per cell and arm, "
                             f"{STEPS} steps, finish"))
    rows = []
    for cell in cells:
        out = {}
        for arm in arms:
            out[arm] = _timing.run_child(__file__, cell, arm, ["--policy", a.policy, "--episodes", a.episodes,
                                                               "--chunk", a.chunk], cwd=REPO)
        ref = out[arms[0]]
        for arm in arms:
            o = out[arm]
            tot = report.steam_counter_sums(o["records"])
            isr = evaluation.mean_ci([r["metrics"]["ISR"] for r in o["records"]])
            diff = "" if arm == arms[0] else report.format_diff(
                evaluation.paired_differences(o["records"], ref["records"], ("ISR",))["ISR"])
            rows.append([cell, arm, "/".join(map(str, o["sizes"])), tot["steam_points_found"], tot["steam_points_kept"],
                         tot["steam_reroutes_dropped"], tot["steam_delays_dropped"], tot["steam_pairs_unformed"],
                         report.format_mean_ci(isr), diff,
                         f"{sum(r['metrics']['CSR'] for r in o['records']):.0f}/{len(o['records'])}",
                         f"{o['runtime_s']:.1f}", _timing.ratio(o["runtime_s"], ref["runtime_s"]),
                         f"{o['cpu_s']:.0f}", f"{o['maxrss_mb']:.0f}"])
    print(report.markdown_table(
        ["cell", "arm", "K/group/re-routes/delays", "points found", "kept", "re-routes dropped", "delays dropped",
         "pairs unformed", "ISR", f"ISR - {arms[0]} (paired)", "solved", "rollout s", f"/ {arms[0]}",
         "process CPU s (with compile)", "peak RSS MB"], rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
