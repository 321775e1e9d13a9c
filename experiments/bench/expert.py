"""Benchmark the in-repo LaCAM expert on the POGEMA benchmark maps.

For every map of the chosen sets (regenerated in-repo, or maps.yaml files), the task is POGEMA's (``GridConfig(map=..., num_agents,
seed)``, positions read from ``env.unwrapped.grid`` minus ``obs_radius``). Every plan is checked with
``validate_solution``. Reported per map set: solve rate within the time limit, SoC / sum of BFS
distances (the lower bound, the in-run baseline), makespan, runtime, high-level nodes.

Example (the full measurement of experiments/results/expert.md):

    python experiments/bench/expert.py --maps random mazes --num-agents 32 --time-limit 10

``--pymapf PYTHON`` also runs pymapf's LaCAM (in another venv, through a subprocess) on the first
``--pymapf-count`` instances of each map set, for comparison.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

import _timing
from steam_jax.experts import NoSolutionError, solve, validate_solution
from steam_jax.maps import benchmark_maps

# the benchmark sets, regenerated in-repo (steam_jax.maps: byte-identical to MAPF-GPT's maps.yaml)
MAP_SETS = ("random", "mazes")

_PYMAPF_SNIPPET = r"""
import json, sys, time
from pymapf import MAPFProblem, GridMap, Agent, LaCAM
d = json.load(sys.stdin)
grid = GridMap(d["obstacles"])
agents = [Agent(f"a{i}", tuple(s), tuple(g)) for i, (s, g) in enumerate(zip(d["starts"], d["goals"]))]
t = time.perf_counter()
try:
    sol = LaCAM(time_limit=d["time_limit"]).solve(MAPFProblem(grid, agents))
    paths = None if sol is None or not getattr(sol, "paths", None) else [sol.paths[f"a{i}"] for i in range(len(agents))]
except Exception as e:  # report, do not crash the benchmark
    paths = None
print(json.dumps({"paths": paths, "runtime": time.perf_counter() - t}))
"""


def pogema_task(map_str: str, num_agents: int, seed: int, obs_radius: int = 5):
    """(obstacles (H, W) bool, starts (N, 2) int32, goals (N, 2) int32) of POGEMA's task."""
    import pogema

    from steam_jax.pogema_bridge import task_from_grid_config

    gc = pogema.GridConfig(
        map=map_str, num_agents=num_agents, seed=seed, obs_radius=obs_radius, on_target="nothing",
        collision_system="soft", observation_type="MAPF", max_episode_steps=128,
    )
    task = task_from_grid_config(gc)
    return np.asarray(task.obstacles, bool), np.asarray(task.starts, np.int32), np.asarray(task.goals, np.int32)[:, 0]


def plan_soc(paths, goals):
    """SoC of a (T+1, N, 2) plan: sum of last arrival times."""
    paths = np.asarray(paths)
    off = np.any(paths != np.asarray(goals)[None], axis=-1)
    t1 = off.shape[0]
    last = np.where(off.any(0), t1 - 1 - np.argmax(off[::-1], 0), -1)
    return int((last + 1).sum())


def run_pymapf(python: str, obstacles, starts, goals, time_limit: float):
    inp = json.dumps(
        {"obstacles": obstacles.astype(int).tolist(), "starts": starts.tolist(), "goals": goals.tolist(),
         "time_limit": time_limit}
    )
    try:
        out = subprocess.run(
            [python, "-c", _PYMAPF_SNIPPET], input=inp, capture_output=True, text=True, timeout=time_limit + 20
        )
        res = json.loads(out.stdout.strip().splitlines()[-1])
    except Exception as e:  # timeout or crash = failure
        return None, float("nan"), str(e)[:80]
    if res["paths"] is None:
        return None, res["runtime"], "no solution"
    n = len(res["paths"])
    t_len = max(len(p) for p in res["paths"])
    paths = np.zeros((t_len, n, 2), np.int64)
    for i, p in enumerate(res["paths"]):
        p = np.asarray(p, np.int64)
        paths[: len(p), i] = p
        paths[len(p) :, i] = p[-1]
    try:
        validate_solution(obstacles, starts, goals, paths)
    except ValueError as e:
        return None, res["runtime"], f"invalid: {e}"
    return paths, res["runtime"], ""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maps", nargs="+", default=list(MAP_SETS),
                    help=f"benchmark map sets {MAP_SETS} or paths to maps.yaml files")
    ap.add_argument("--num-agents", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0, help="POGEMA task seed (the eval configs use 0)")
    ap.add_argument("--solver-seed", type=int, default=0)
    ap.add_argument("--limit", type=int, default=None, help="only the first LIMIT maps of each set")
    ap.add_argument("--time-limit", type=float, default=10.0)
    ap.add_argument("--refine", action="store_true", help="LaCAM* anytime refinement until --refine-time")
    ap.add_argument("--refine-time", type=float, default=None,
                    help="time limit when refining (default: --time-limit)")
    ap.add_argument("--pymapf", default=None, help="python of a venv with pymapf installed")
    ap.add_argument("--pymapf-count", type=int, default=16)
    ap.add_argument("--json", type=Path, default=None, help="write per-instance rows here")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)

    print(_timing.provenance("expert", f"{args.num_agents} agents, time limit {args.time_limit} s"), flush=True)
    # load the numba cache (or compile) once, outside the per-instance timings
    t_warm = time.perf_counter()
    solve(np.zeros((3, 3), bool), np.array([[0, 0], [2, 2]]), np.array([[2, 2], [0, 0]]), refine=True, refine_iters=2)
    print(f"warm-up (numba cache load / compile) {time.perf_counter() - t_warm:.2f} s", flush=True)
    rows = []
    t_all = time.perf_counter()
    summary = []
    for name in args.maps:
        if name.endswith(".yaml"):
            maps = yaml.safe_load(Path(name).read_text())
        elif name in MAP_SETS:
            maps = benchmark_maps(name)
        else:
            raise SystemExit(f"--maps {name!r}: expected one of {MAP_SETS} or a maps.yaml path")
        items = list(maps.items())[: args.limit]
        res = []
        for k, (map_name, map_str) in enumerate(items):
            obstacles, starts, goals = pogema_task(map_str, args.num_agents, args.seed)
            row = {"set": name, "map": map_name, "agents": len(starts)}
            tl = args.refine_time if (args.refine and args.refine_time) else args.time_limit
            try:
                sol = solve(obstacles, starts, goals, time_limit=tl, seed=args.solver_seed, refine=args.refine)
                validate_solution(obstacles, starts, goals, sol.paths)
                row.update(solved=True, soc=sol.soc, lb=sol.lower_bound, ratio=sol.soc / max(sol.lower_bound, 1),
                           makespan=sol.makespan, runtime=sol.runtime, nodes=sol.nodes)
            except NoSolutionError as e:
                row.update(solved=False, error=str(e), lb=None)
            if args.pymapf and k < args.pymapf_count:
                p, rt, err = run_pymapf(args.pymapf, obstacles, starts, goals, args.time_limit)
                if p is None:
                    row.update(pymapf_solved=False, pymapf_error=err)
                else:
                    lb = row.get("lb") or 1
                    row.update(pymapf_solved=True, pymapf_ratio=plan_soc(p, goals) / lb, pymapf_runtime=rt)
            if args.verbose:
                print(json.dumps(row), flush=True)
            res.append(row)
        rows += res
        ok = [r for r in res if r["solved"]]
        ratios = np.array([r["ratio"] for r in ok])
        rts = np.array([r["runtime"] for r in ok]) if ok else np.array([np.nan])
        line = {
            "set": name, "instances": len(res), "solved": len(ok), "solve_rate": len(ok) / max(len(res), 1),
            "soc_over_lb_mean": float(ratios.mean()) if ok else None,
            "soc_over_lb_median": float(np.median(ratios)) if ok else None,
            "soc_over_lb_max": float(ratios.max()) if ok else None,
            "runtime_median_s": float(np.median(rts)), "runtime_max_s": float(np.max(rts)),
            "runtime_total_s": float(np.nansum([r.get("runtime", args.time_limit) for r in res])),
        }
        if args.pymapf:
            pm = [r for r in res if "pymapf_solved" in r]
            pm_ok = [r for r in pm if r["pymapf_solved"]]
            line["pymapf"] = {
                "instances": len(pm), "solved": len(pm_ok),
                "soc_over_lb_mean": float(np.mean([r["pymapf_ratio"] for r in pm_ok])) if pm_ok else None,
                "ours_on_same_mean": float(np.mean([r["ratio"] for r in pm if r["solved"]])) if pm else None,
            }
        summary.append(line)
        print(json.dumps(line), flush=True)
    print(f"total wall time {time.perf_counter() - t_all:.1f} s", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))
    return summary


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
