"""STEAM's update cost, against the bare policy and against an earlier version of the package.

    # side by side with a frozen copy of an earlier commit (``git worktree add BASE <rev>``)
    python experiments/bench/steam_speed.py --cells scaling64,scaling20,sweep27 --episodes 32 \
        --baseline-src BASE
    # where the update's time goes, and a whole rollout's (this version only)
    python experiments/bench/steam_speed.py --profile --episodes 16
    python experiments/bench/steam_speed.py --trace --episodes 16 --cells scaling64

Cells (greedy, argmax, soft collisions, ``--max-steps`` 128, STEAM at ``--setting``; E distinct random maps of density 0.3 with
``tasks.sample_task`` tasks, as in ``scaling.py``):

* ``scaling64``: 64 agents on 64x64; ``scaling20``: 64 agents on 20x20;
* ``sweep27``: greedy + STEAM over alpha x gamma_time x gamma_dist = 3 x 3 x 3 settings of the 20x20 tasks,
  one ``runner.sweep_rollout``;
* ``mazes64``, ``warehouse192``: the POGEMA benchmark's first E maze maps with 64 agents, and its
  warehouse with 192 agents (task seeds 0..E-1), for ``--policy mapf-gpt``: STEAM's share of a
  step of the learned policy.

Each (cell, arm, source) runs in its own process (``PYTHONPATH`` = the source), so the baseline imports
its own code; the rounds alternate between the sources so that a change in the machine's load hits both.
Per call: one jitted ``runner.batch_rollout`` of all E episodes (compile excluded), wall and CPU seconds.
The table prints the ratio of greedy + STEAM to greedy alone, and of the baseline to this version; the
last column says whether every episode's metrics are identical between the two sources.

``--curve 16,32,64``: one update's CPU time against its number of congestion points (every buffer
'auto', so nothing is dropped), more agents on one ``--curve-size`` map.

``--trace``: one batched rollout of each cell under XLA's profiler, each thunk's own time and the
number of thunks run summed by the named scope of STEAM's part (``steam_predict``, ``steam_points``,
``steam_probes``, ``steam_fields``, ``steam_delays``, ``steam_temporal``, ``steam_emergent``) or
outside STEAM.

``--profile``: the parts of one congestion-aware update (prediction, points, probes, corrected fields)
on the first observation of the cell's episodes, vmapped over them, with the iterations the weighted
relaxation needs per field against the batch maximum.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
from pathlib import Path

import _timing

CELLS = {"scaling64": (64, 64), "scaling20": (20, 64), "sweep27": (20, 64),
         "mazes64": ("mazes", 64), "warehouse192": ("warehouse", 192)}


def make_tasks(episodes, size, agents, kind="random"):
    """E tasks of ``agents`` agents: on a POGEMA benchmark set when ``size`` names one (its first maps,
    the exact pogema tasks), else on E distinct generated size x size maps of density 0.3, ``kind``
    'random' or 'maze' (a map whose components cannot hold the agents is skipped)."""
    import jax

    from steam_jax import maps, tasks

    if isinstance(size, str):
        from steam_jax import evaluation
        from steam_jax.env import EnvConfig

        sets = maps.benchmark_maps(size)
        names = sorted(sets)[:episodes] if size != "warehouse" else [next(iter(sets))] * episodes
        specs = [evaluation.EpisodeSpec(name, sets[name], agents, e) for e, name in enumerate(names)]
        return tasks.batch_tasks([evaluation.task_for_spec(sp, EnvConfig()) for sp in specs])
    generate = {"random": maps.random_map, "maze": maps.maze_map}[kind]
    batch, seed = [], 0
    while len(batch) < episodes:
        try:
            batch.append(tasks.sample_task(jax.random.fold_in(jax.random.PRNGKey(1), seed),
                                           generate(seed, size, size, 0.3), agents))
        except ValueError:
            pass
        seed += 1
        if seed > 50 * episodes + 50:
            raise ValueError(f"could not place {agents} agents on {kind} {size}x{size} maps")
    return tasks.batch_tasks(batch)


def _first_observations(tb, agents, max_steps):
    """Each episode's first observation, batched, with its static cost-to-go fields."""
    import jax
    import jax.numpy as jnp

    from steam_jax import cost2go, env, runner

    cfg = env.EnvConfig(max_episode_steps=max_steps)

    def obs_of(task):
        st = env.reset(cfg, task)
        return runner.observation(st, cost2go.distance_fields(st.obstacles, st.goals), jnp.zeros((agents,), jnp.int32))

    return jax.jit(jax.vmap(obs_of))(tb)


def _child(a) -> None:
    import jax
    import numpy as np

    from steam_jax import runner
    from steam_jax.env import EnvConfig
    from steam_jax.policies.greedy import make_greedy_policy
    from steam_jax.steam import SteamConfig, wrap

    size, agents = CELLS[a.cell]
    cfg = EnvConfig("soft", "nothing", a.max_steps, 5)
    tb = make_tasks(a.episodes, size, agents)
    keys = jax.random.split(jax.random.PRNGKey(0), a.episodes)
    if a.policy == "greedy":
        inner = make_greedy_policy()
    else:
        from steam_jax.policies.registry import make_policy

        inner = make_policy(a.policy, dtype=a.dtype, max_episode_steps=a.max_steps)
    policy = inner if a.arm == "greedy" else wrap(inner, SteamConfig(episode_steps=a.max_steps, **_timing.steam_fields(a.setting)))
    if a.cell == "sweep27" and a.arm != "greedy":
        from steam_jax import sweep

        grid = {"alpha": [0.1, 0.3, 0.5], "gamma_time": [2.0, 4.0, 8.0], "gamma_dist": [2.0, 4.0, 8.0]}
        params = sweep.make_param_grid(policy.params, grid)[0]
        fn = jax.jit(lambda p, t, k: runner.sweep_rollout(cfg, policy, p, t, k).metrics)
    else:
        params = policy.params
        fn = jax.jit(lambda p, t, k: runner.batch_rollout(cfg, policy, p, t, k).metrics)
    t = _timing.measure({"run": lambda: fn(params, tb, keys)}, repeats=a.repeats)["run"]
    metrics = jax.device_get(fn(params, tb, keys))
    digest = {k: hashlib.sha256(np.ascontiguousarray(np.asarray(v)).tobytes()).hexdigest() for k, v in metrics.items()}
    print(json.dumps({"compile_s": t.compile_s, "compile_cpu_s": t.compile_cpu_s, "wall": t.wall_min, "cpu": t.cpu_min,
                      "csr": float(np.mean(metrics["CSR"])), "digest": digest}))


def _same(a: dict, b: dict) -> str:
    """'yes' when every metric both versions report is identical in every episode."""
    common = sorted(set(a) & set(b))
    diff = [k for k in common if a[k] != b[k]]
    return f"NO ({', '.join(diff)})" if diff else f"yes ({len(common)} metrics)"


def _run_child(src, a, cell, arm) -> dict:
    args = ["--episodes", a.episodes, "--max-steps", a.max_steps, "--repeats", a.repeats, "--setting", a.setting]
    if a.policy != "greedy":
        args += ["--policy", a.policy] + (["--dtype", a.dtype] if a.dtype else [])
    return _timing.run_child(__file__, cell, arm, args, cwd=src, env=dict(os.environ, PYTHONPATH=os.path.abspath(src)))


def _profile(a) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax import lax

    from steam_jax import cost2go
    from steam_jax.steam import SteamConfig, make_params
    from steam_jax.steam import predict, spatial
    from steam_jax.steam.wrapper import congestion_update

    for cell in a.cells:
        size, n = CELLS[cell]
        obs = _first_observations(make_tasks(a.episodes, size, n), n, a.max_steps)
        scfg = SteamConfig(episode_steps=a.max_steps, **_timing.steam_fields(a.setting))
        sp = make_params(scfg)
        kept, group, reroutes, _ = scfg.sizes(n)
        u = jax.jit(jax.vmap(lambda o: congestion_update(scfg, sp, o)))(obs)
        horizon = scfg.resolved_horizon((size, size))
        m = min(n, kept, reroutes)
        big = jnp.iinfo(jnp.int32).max

        def parts(o, u):
            return {
                "predict": lambda: predict.predict_paths(o.fields, o.obstacles, o.positions, horizon),
                "points": lambda: predict.congestion_points(u["paths"], o.active, size, kept, False,
                                                            group, jnp.int32(a.max_steps), size * size),
                # as the wrapper calls it: each vertex's predecessor, the distance planes made per episode
                "probes": lambda: spatial.probe(o.obstacles, o.fields, o.positions, o.goals,
                                                u["points"].agents.reshape(-1), u["points"].cells.reshape(-1, 2),
                                                jnp.repeat(u["points"].valid, 2), sp.penalty,
                                                u["paths"][u["points"].agents, u["points"].h[:, None] - 1].reshape(-1, 2),
                                                u["planes"]),
                "fields": lambda: spatial.corrected_fields(o.obstacles, o.goals, o.fields, u["penalties"],
                                                           jnp.where(u["rerouted"], 0, big), m, scfg.corrected_field),
            }

        u = {**u, "planes": jax.jit(jax.vmap(cost2go.distance_planes))(obs.fields)}
        fns = {name: jax.jit(jax.vmap(lambda o, u, name=name: parts(o, u)[name]())) for name in parts(obs, u)}
        fns["update"] = jax.jit(jax.vmap(lambda o: congestion_update(scfg, sp, o)))
        calls = {k: (lambda f=f, k=k: f(obs) if k == "update" else f(obs, u)) for k, f in fns.items()}
        t = _timing.measure(calls, repeats=a.repeats)

        def iters(o, pen, rer):  # iterations to convergence per field, from +inf and warm-started
            order = jnp.argsort(~rer, stable=True)[:m]
            w = jnp.where(~o.obstacles[None], 1.0 + pen[order], jnp.inf)
            goal = cost2go._goal_onehot(o.obstacles.shape, o.goals[order], ~o.obstacles)
            warm = cost2go.masked_bfs_fields(~o.obstacles[None] & (w == 1.0), o.goals[order])
            out = []
            for d0 in (jnp.where(goal, 0.0, jnp.inf), jnp.where(goal, 0.0, warm)):
                def body(c):
                    d, it, last = c
                    new = jnp.where(~o.obstacles[None], jnp.minimum(d, cost2go._min4(w + d)), jnp.inf)
                    return new, it + 1, jnp.where(jnp.any(new < d, axis=(1, 2)), it + 1, last)
                out.append(lax.while_loop(lambda c: jnp.any(c[2] == c[1]), body, (d0, 0, jnp.zeros((m,), jnp.int32)))[2])
            return out[0], out[1], rer[order]

        cold, warm, wanted = (np.asarray(x) for x in jax.jit(jax.vmap(iters))(obs, u["penalties"], u["rerouted"]))
        found = np.asarray(u["points"].num_found)
        print(f"\n## {cell}: {n} agents, {size}x{size}, {a.episodes} episodes, first update; CPU ms per update "
              f"of the batch (min of {a.repeats})")
        print("| part | CPU ms | wall ms | share of the update |")
        print("|---|---|---|---|")
        for k, v in t.items():
            print(f"| {k} | {v.cpu_min * 1e3:.1f} | {v.wall_min * 1e3:.1f} | {_timing.ratio(v.cpu_min, t['update'].cpu_min, '{:.0%}')} |")
        print(f"points found per episode: mean {found.mean():.0f}, max {found.max()}; re-routed agents: mean "
              f"{wanted.sum(1).mean():.1f} of {m} field slots")
        for name, it in (("from +inf", cold), ("warm-started", warm)):
            w_it = it[wanted]
            print(f"relaxation iterations {name}: batch max {it.max()}, per-episode max (mean) {it.max(1).mean():.1f}, "
                  f"re-routed fields mean {w_it.mean() if w_it.size else 0:.1f}, share of re-routed fields needing > 8: "
                  f"{(w_it > 8).mean() if w_it.size else 0:.2f}")


def _trace(a) -> None:
    """Where a whole batched rollout's time goes: XLA's profiler over one call, the time of every
    kernel thunk (loops and calls, which hold others, are not counted) attributed to the named scope of
    STEAM's part it belongs to (``steam_predict``, ``steam_probes``, ...; the op metadata of the
    compiled program, read with ``_hlo``)."""
    import re

    import jax

    import _hlo
    from steam_jax import runner
    from steam_jax.env import EnvConfig
    from steam_jax.policies.greedy import make_greedy_policy
    from steam_jax.steam import SteamConfig, wrap

    for cell in a.cells:
        size, agents = CELLS[cell]
        tb = make_tasks(a.episodes, size, agents)
        keys = jax.random.split(jax.random.PRNGKey(0), a.episodes)
        pol = wrap(make_greedy_policy(), SteamConfig(episode_steps=a.max_steps, **_timing.steam_fields(a.setting)))
        cfg = EnvConfig("soft", "nothing", a.max_steps, 5)
        fn = jax.jit(lambda p, t, k: runner.batch_rollout(cfg, pol, p, t, k).metrics)
        comps, _ = _hlo.parse(fn.lower(pol.params, tb, keys).compile().as_text())
        parts_of = {}
        for ins in (i for instrs in comps.values() for i in instrs if i.op not in ("while", "conditional", "call")):
            meta = re.search(r'op_name="([^"]*)"', ins.attrs)
            scopes = re.findall(r"steam_[a-z_]+", meta.group(1)) if meta else []  # also inside vmap(...)
            named = [x for x in scopes if x != "steam_update"]
            parts_of[ins.name] = (named[-1] if named else "steam_update (rest)" if scopes
                                  else "outside STEAM" if meta else "no op metadata (copies, scans)")
        ms, wall, cpu, runs = _timing.profile_parts(fn, (pol.params, tb, keys), 1, parts_of)
        total = sum(ms.values())
        print(f"\n## {cell}: {agents} agents, {size}x{size}, {a.episodes} episodes, one batched rollout of greedy + STEAM; "
              f"kernel thunk time {total:.0f} ms of {cpu * 1e3:.0f} CPU-ms ({wall * 1e3:.0f} ms wall), "
              f"{sum(runs.values()):,.0f} thunks run")
        # the thunks' count shows the runtime's share: each costs a few microseconds beside its kernel
        print("| part | ms | share | thunks run |")
        print("|---|---|---|---|")
        for k, v in ms.most_common():
            print(f"| {k} | {v:.1f} | {v / total:.1%} | {runs[k]:,.0f} |")


def _curve(a) -> None:
    """One update's cost against the number of congestion points: every buffer 'auto' (nothing
    dropped), more agents on one map size, the first observation of each episode, vmapped."""
    import jax
    import numpy as np

    from steam_jax.steam import SteamConfig, make_params
    from steam_jax.steam.wrapper import congestion_update

    size = a.curve_size
    print(f"\n## one update against its congestion points: {size}x{size} random maps (density 0.3), {a.episodes} "
          f"episodes, first observation, every buffer 'auto'; CPU ms per episode (min of {a.repeats})")
    print("| agents | points found (mean / max) | K | re-routed (mean) | delayed (mean) | CPU ms / update | "
          "CPU us / point |")
    print("|---|---|---|---|---|---|---|")
    for n in a.curve:
        obs = _first_observations(make_tasks(a.episodes, size, n), n, a.max_steps)
        scfg = SteamConfig(episode_steps=a.max_steps, **{**_timing.STEAM_WORK, **dict(
            max_points="auto", pair_group="auto", max_rerouted="auto", max_delayed="auto")})
        sp = make_params(scfg)
        fn = jax.jit(jax.vmap(lambda o: congestion_update(scfg, sp, o)))
        t = _timing.measure({"update": lambda: fn(obs)}, repeats=a.repeats)["update"]
        u = jax.device_get(fn(obs))
        found = np.asarray(u["points"].num_found)
        rer = np.asarray(u["rerouted"]).sum(1).mean()
        dly = (np.asarray(u["slot"]) >= 0).sum(1).mean()
        ms = t.cpu_min * 1e3 / a.episodes
        print(f"| {n} | {found.mean():.0f} / {found.max()} | {scfg.sizes(n)[0]} | {rer:.1f} | {dly:.1f} | {ms:.1f} | "
              f"{1e3 * ms / max(found.mean(), 1):.0f} |", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", default="scaling64,scaling20", help="comma-separated, of " + ", ".join(CELLS))
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--max-steps", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=2, help="timed calls per process (least disturbed kept)")
    ap.add_argument("--rounds", type=int, default=1, help="alternating rounds of processes per source")
    ap.add_argument("--baseline-src", help="root of a checkout of an earlier version to compare against")
    ap.add_argument("--policy", default="greedy", help="the policy STEAM wraps: greedy, or a registered name "
                    "(e.g. mapf-gpt, its default checkpoint; default: %(default)s)")
    ap.add_argument("--dtype", default=None, help="network dtype of --policy (default: the policy's)")
    ap.add_argument("--setting", default="work", choices=_timing.SETTINGS,
                    help="STEAM's setting: work = fixed buffers, every re-route kept (_timing.STEAM_WORK, the same work "
                         "in every version); defaults = each source's own SteamConfig() defaults")
    ap.add_argument("--profile", action="store_true", help="the parts of one update (this version only)")
    ap.add_argument("--trace", action="store_true", help="the parts of one whole batched rollout, from XLA's "
                    "profiler (this version only)")
    ap.add_argument("--curve", help="comma-separated agent counts: one update's cost against its congestion points")
    ap.add_argument("--curve-size", type=int, default=32, help="map side of --curve (default %(default)s)")
    _timing.add_child_flags(ap)
    a = _timing.parse_cells(ap, argv, CELLS, _child)
    if a is None:
        return 0
    if a.baseline_src and not (Path(a.baseline_src) / "steam_jax" / "__init__.py").is_file():
        ap.error(f"--baseline-src {a.baseline_src!r} holds no steam_jax package")
    print(_timing.provenance("steam_speed", f"{a.episodes} episodes per cell, {a.max_steps} steps, policy {a.policy}"))
    if a.profile or a.trace:
        (_profile if a.profile else _trace)(a)
        return 0
    if a.curve:
        try:
            a.curve = [int(x) for x in a.curve.split(",") if x]
        except ValueError:
            ap.error(f"--curve takes comma-separated agent counts, got {a.curve!r}")
        if not a.curve or min(a.curve) < 2:
            ap.error("--curve needs agent counts >= 2")
        _curve(a)
        return 0
    here = str(Path(__file__).resolve().parents[2])
    sources = {"this": here} | ({"baseline": a.baseline_src} if a.baseline_src else {})
    print(f"| cell | arm | source | first call s (CPU s) | wall s | CPU s | / {a.policy} (wall) | / {a.policy} (CPU) "
          "| baseline / this (wall) | metrics identical |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for cell in a.cells:
        res = {}
        for _ in range(a.rounds):
            for arm in ("greedy", "steam"):
                for name, src in sources.items():
                    r = _run_child(src, a, cell, arm)
                    best = res.get((arm, name))
                    res[(arm, name)] = r if best is None or r["wall"] < best["wall"] else best
        for arm in ("greedy", "steam"):
            for name in sources:
                r = res[(arm, name)]
                base = res.get((arm, "baseline"))
                same = "n/a" if base is None or name == "baseline" else _same(base["digest"], r["digest"])
                label = a.policy if arm == "greedy" else f"{a.policy} + STEAM" + (" x 27" if cell == "sweep27" else "")
                print(f"| {cell} | {label} | {name} "
                      f"| {r['compile_s']:.1f} ({r['compile_cpu_s']:.1f}) | {r['wall']:.2f} | {r['cpu']:.2f} "
                      f"| {_timing.ratio(r['wall'], res[('greedy', name)]['wall'])} "
                      f"| {_timing.ratio(r['cpu'], res[('greedy', name)]['cpu'])} "
                      f"| {_timing.ratio(base['wall'], r['wall']) if base and name != 'baseline' else ''} | {same} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
