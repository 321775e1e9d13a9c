"""Scaling of batched evaluation over episodes, agents, map size and processes.

For every (arm, map size, episodes) setting and every layout PxD (P processes of D devices each, a
``jax.distributed`` job over gloo on CPU; 1x1 is the plain single-process run) the parent starts a
fresh job, so each row's peak memory is its own, and the job reports:

* ``compile_s``: ``lower + compile`` of the one function that runs all E episodes (max over processes);
* ``run_s``: one execution of it (min over ``--repeats``, ``_timing.call_once``); ``gather_s`` (JSON only): the metrics'
  all-gather to every process afterwards;
* ``eps/s`` = E x settings / run_s and ``agent-steps/s`` = executed steps summed over every episode
  and setting, x N, / run_s;
* ``rss_MiB``: ``resource.getrusage`` peak resident memory of each process (the max is shown);
  ``--memory FILE...`` turns earlier ``--out`` files into the table of memory per episode and the
  largest batch that fits a budget (``memory_table``).

Arms: ``greedy``, ``greedy-steam`` (STEAM at its defaults) and ``sweep27`` (greedy+STEAM over
alpha x gamma_time x gamma_dist = 3 x 3 x 3 settings of the same E episodes in one compile,
``runner.sweep_rollout``). Tasks: E distinct random maps (``maps.random_map(seed=e)``, density 0.3)
with ``tasks.sample_task`` tasks, ``--max-steps`` steps, soft collisions, argmax actions (greedy's default).

Ratios in the printed table are against baselines measured in the same invocation: ``x 1x1`` = eps/s
over the 1x1 row of the same setting; ``x E0`` = eps/s and memory over the smallest E of the same
arm / size / layout. A job that fails (e.g. out of memory) becomes a row with its error.

    # tiny smoke run (seconds of compute)
    python experiments/bench/scaling.py --episodes 8 --agents 8 --sizes 8 --layouts 1x1,2x1 --max-steps 16
    # the full table (hours on 2 cores)
    python experiments/bench/scaling.py --episodes 256,1024,4096 --agents 64 --sizes 20,64 \
        --arms greedy,greedy-steam --layouts 1x1,2x1 --out experiments/results/scaling.json
    python experiments/bench/scaling.py --episodes 256 --agents 64 --sizes 20,64 --arms sweep27 \
        --layouts 1x1,2x1 --out experiments/results/scaling_sweep.json
    # memory per episode and the largest batch in 24 GiB, from those files
    python experiments/bench/scaling.py --memory experiments/results/scaling_*.json --budget-gib 24

Children are this script with ``--child`` (one per process; ``--coordinator`` etc. as for
``steam-jax eval``), so a multi-node run can start them by hand too.
"""

from __future__ import annotations

import argparse
import collections
import datetime
import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import _timing

ROOT = Path(__file__).resolve().parents[2]


def _child(a) -> int:
    """One process of one job: build tasks, compile, run, gather; print a JSON line."""
    from steam_jax import distributed

    if a.num_processes > 1:
        distributed.initialize(a.coordinator, a.num_processes, a.process_id, init_timeout=120,
                               heartbeat_timeout=120, announce=False)
    import resource

    import jax
    import numpy as np

    from steam_jax import maps, runner, steam, sweep, tasks
    from steam_jax.env import EnvConfig
    from steam_jax.policies.greedy import make_greedy_policy

    t0 = time.perf_counter()
    cfg = EnvConfig("soft", "nothing", a.max_steps, 5)
    batch, seed = [], 0
    while len(batch) < a.episodes:  # E distinct tasks (a map whose components cannot hold N is skipped)
        m = maps.random_map(seed, a.size, a.size, 0.3)
        try:
            batch.append(tasks.sample_task(jax.random.fold_in(jax.random.PRNGKey(1), seed), m, a.agents))
        except ValueError:
            pass
        seed += 1
    task_batch = tasks.batch_tasks(batch)
    keys = jax.vmap(lambda k: jax.random.fold_in(jax.random.PRNGKey(0), k))(np.arange(a.episodes))
    build_s = time.perf_counter() - t0

    pol = make_greedy_policy()
    settings = 1
    if a.arm != "greedy":
        pol = steam.wrap(pol, steam.SteamConfig(episode_steps=a.max_steps, **_timing.STEAM_WORK))
    params = pol.params
    if a.arm == "sweep27":
        params, labels, _ = sweep.make_param_grid(pol.params, {"alpha": [0.0, 0.3, 1.0], "gamma_time": [0.0, 4.0, 8.0],
                                                               "gamma_dist": [0.0, 4.0, 8.0]})
        settings = len(labels)
        fn = lambda p, t, k: runner.sweep_rollout(cfg, pol, p, t, k).metrics  # noqa: E731
    else:
        fn = lambda p, t, k: runner.batch_rollout(cfg, pol, p, t, k).metrics  # noqa: E731

    n_dev = jax.device_count()
    if n_dev == 1:  # the plain single-device path (what `steam-jax eval` runs without --devices)
        fn = jax.jit(fn)
    else:  # the multi-device / multi-process path of evaluation.evaluate
        mesh = distributed.episode_mesh()
        if a.episodes % n_dev:
            raise SystemExit(f"--episodes {a.episodes} must be a multiple of the {n_dev} devices here")
        fn = distributed.over_episodes(fn, mesh, sweep=a.arm == "sweep27")
        task_batch, keys = distributed.put((task_batch, keys), distributed.episode_sharding(mesh))
        params = distributed.put(params, distributed.replicated(mesh))
    t0 = time.perf_counter()
    compiled = fn.lower(params, task_batch, keys).compile()
    compile_s = time.perf_counter() - t0
    out = compiled(params, task_batch, keys)  # compiled already: the first call is a run like the others
    runs = [_timing.call_once(lambda: compiled(params, task_batch, keys))[0] for _ in range(a.repeats)]
    t0 = time.perf_counter()
    m = distributed.to_host(out)  # the all-gather (its first call compiles a small identity: not in run_s)
    gather_s = time.perf_counter() - t0
    steps = float(np.sum(m["steps"]))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    print("BENCH " + json.dumps({
        "process": jax.process_index(), "compile_s": compile_s, "run_s": min(runs), "gather_s": gather_s, "build_s": build_s,
        "rss_MiB": rss, "settings": settings, "agent_steps": steps * a.agents, "devices": n_dev,
        "mean_ISR": float(np.mean(m["ISR"])), "backend": jax.default_backend(),
    }), flush=True)
    return 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _job(a, arm, size, agents, episodes, procs, devs) -> dict:
    """Start one job (``procs`` local processes of ``devs`` devices) and merge its processes' lines."""
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", a.platform)
    if devs > 1:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devs}").strip()
    base = [sys.executable, __file__, "--child", "--arm", arm, "--size", str(size), "--episodes", str(episodes),
            "--agents", str(agents), "--max-steps", str(a.max_steps), "--repeats", str(a.repeats),
            "--num-processes", str(procs), "--coordinator", f"127.0.0.1:{_free_port()}"]
    ps = [subprocess.Popen([*base, "--process-id", str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env=env, cwd=ROOT) for i in range(procs)]
    outs = [p.communicate(timeout=a.timeout) for p in ps]
    row = {"arm": arm, "size": size, "agents": agents, "episodes": episodes, "layout": f"{procs}x{devs}"}
    lines = [json.loads(ln[6:]) for o, _ in outs for ln in o.splitlines() if ln.startswith("BENCH ")]
    if any(p.returncode for p in ps) or len(lines) != procs:
        err = next((e for p, (_, e) in zip(ps, outs) if p.returncode), outs[0][1])
        lines_e = err.strip().splitlines() or ["?"]
        # the exception's own line, not jax's closing "frames removed" note that follows it
        what = next((ln for ln in reversed(lines_e) if re.match(r"^[\w.]+(Error|Exception|Exit)\b", ln)), lines_e[-1])
        row["error"] = f"rc {[p.returncode for p in ps]}: " + what[:300]
        row["stderr_tail"] = lines_e[-40:]
        return row
    p0 = next(ln for ln in lines if ln["process"] == 0)
    row.update(compile_s=max(ln["compile_s"] for ln in lines), run_s=p0["run_s"], gather_s=p0["gather_s"], build_s=p0["build_s"],
               rss_MiB=max(ln["rss_MiB"] for ln in lines), rss_each_MiB=[round(ln["rss_MiB"]) for ln in lines],
               settings=p0["settings"], mean_ISR=p0["mean_ISR"], backend=p0["backend"])
    row["eps_per_s"] = episodes * p0["settings"] / p0["run_s"]
    row["agent_steps_per_s"] = p0["agent_steps"] / p0["run_s"]  # "steps" already spans every sweep setting
    return row


def _table(rows) -> str:
    from steam_jax import report

    def base(r, key):
        return next((b for b in rows if "error" not in b and all(b[k] == r[k] for k in key)), None)

    head = ["arm", "size", "N", "E", "PxD", "compile s", "run s", "eps/s", "agent-steps/s", "peak RSS MiB",
            "x 1x1", "x E0 eps/s", "x E0 RSS"]
    body = []
    for r in rows:
        cells = [r["arm"], f"{r['size']}x{r['size']}", str(r["agents"]), str(r["episodes"]), r["layout"]]
        if "error" in r:
            body.append(cells + [f"failed: {r['error']}"] + [""] * (len(head) - 6))
            continue
        one = base({**r, "layout": "1x1"}, ("arm", "size", "agents", "episodes", "layout"))
        e0 = min((b for b in rows if "error" not in b and all(b[k] == r[k] for k in ("arm", "size", "agents", "layout"))),
                 key=lambda b: b["episodes"])
        body.append(cells + [f"{r['compile_s']:.1f}", f"{r['run_s']:.2f}", f"{r['eps_per_s']:.1f}", f"{r['agent_steps_per_s']:.3g}",
                             f"{r['rss_MiB']:.0f}", f"{r['eps_per_s'] / one['eps_per_s']:.2f}" if one else "-",
                             f"{r['eps_per_s'] / e0['eps_per_s']:.2f}", f"{r['rss_MiB'] / e0['rss_MiB']:.2f}"])
    return report.markdown_table(head, body)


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


def memory_table(files, budget_gib: float) -> str:
    """Memory slopes of earlier ``--out`` files: for every (arm, map size, agents, layout) with at
    least two episode counts, the slope of peak RSS between the two largest E, in episodes' worth of
    ``N x H x W`` float32 fields (64 x 400 x 4 B = 100 KiB on 20x20 with 64 agents), and the largest E
    that fits ``budget_gib`` extrapolated from it. A sweep's E counts episode-settings (episodes x
    settings, each its own rollout). For a PxD layout the RSS is the largest process's, which holds
    E / P episodes, so its slope per episode of the job is multiplied by P before it is converted."""
    from steam_jax import report

    rows = [r for f in files for r in json.loads(Path(f).read_text())["rows"]]
    head = ["arm", "size", "N", "layout", "E pair", "peak RSS MiB", "MiB / episode", "N x H x W fields / episode",
            "fixed MiB", f"largest E in {budget_gib:g} GiB"]
    return report.markdown_table(head, ([s["arm"], f"{s['size']}x{s['size']}", s["agents"], s["layout"], f"{s['e1']} -> {s['e2']}",
                                         f"{s['rss1']:.0f} -> {s['rss2']:.0f}", f"{s['mib_per_episode']:.3f}",
                                         f"{s['fields_per_episode']:.1f}", f"{s['fixed_mib']:.0f}", f"{s['largest_fit']:,}"]
                                        for s in slopes(rows, budget_gib * 1024)))


def _ints(text):
    return [int(x) for x in str(text).split(",") if x.strip()]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=_ints, default=[256, 1024, 4096])
    p.add_argument("--agents", type=_ints, default=[64])
    p.add_argument("--sizes", type=_ints, default=[20, 64])
    p.add_argument("--arms", default="greedy,greedy-steam")
    p.add_argument("--layouts", default="1x1,2x1", help="PxD: P processes with D devices each")
    p.add_argument("--max-steps", type=int, default=128)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--platform", default="cpu", help="JAX_PLATFORMS for the jobs")
    p.add_argument("--timeout", type=int, default=6 * 3600, help="seconds per job")
    p.add_argument("--out", help="write the rows as JSON here")
    p.add_argument("--memory", nargs="+", metavar="JSON", help="only print the memory table of these earlier --out files")
    p.add_argument("--budget-gib", type=float, default=24.0, help="memory budget of the --memory table")
    # one process of a job (started by the parent, or by hand on several nodes)
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--arm", help=argparse.SUPPRESS)
    p.add_argument("--size", type=int, help=argparse.SUPPRESS)
    p.add_argument("--coordinator")
    p.add_argument("--num-processes", type=int, default=1)
    p.add_argument("--process-id", type=int, default=0)
    a = p.parse_args(argv)
    if a.memory:
        if a.budget_gib <= 0:
            raise SystemExit("--budget-gib must be > 0")
        print(memory_table(a.memory, a.budget_gib))
        return 0
    if a.child:
        a.episodes, a.agents = a.episodes[0], a.agents[0]
        return _child(a)
    arms = [x for x in a.arms.split(",") if x]
    bad = [x for x in arms if x not in ("greedy", "greedy-steam", "sweep27")]
    if bad:
        raise SystemExit(f"unknown arms {bad} (greedy, greedy-steam, sweep27)")
    layouts = [tuple(int(v) for v in s.split("x")) for s in a.layouts.split(",")]
    for procs, devs in layouts:
        bad_e = [e for e in a.episodes if e % (procs * devs)]
        if bad_e:
            raise SystemExit(f"episodes {bad_e} are not multiples of layout {procs}x{devs}'s {procs * devs} devices")
    if a.out:
        sys.path.insert(0, str(ROOT))
        from steam_jax._io import check_writable

        check_writable(a.out)
    started = datetime.datetime.now(datetime.timezone.utc)
    print(_timing.provenance("scaling", f"N={','.join(map(str, a.agents))}, {a.max_steps} steps"), flush=True)
    rows = []
    for arm in arms:
        for size in a.sizes:
            for agents in a.agents:
                for episodes in a.episodes:
                    for procs, devs in layouts:
                        r = _job(a, arm, size, agents, episodes, procs, devs)
                        rows.append(r)
                        print(json.dumps(r), flush=True)
    print(_table(rows))
    if a.out:
        from steam_jax._io import atomic_write_json

        atomic_write_json(a.out, {"started": started.isoformat(), "cpus": os.cpu_count(), "cpu": _timing.cpu(),
                                  "argv": sys.argv[1:], "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
