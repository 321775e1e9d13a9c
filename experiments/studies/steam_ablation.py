"""STEAM ablation with the greedy (argmax) policy on dense benchmark instances.

Cells: benchmark mazes (first E maps, seed 0) with 48 and 64 agents, the warehouse (seeds 0..E-1) with
128 and 192 agents; exact pogema tasks (``evaluation.task_for_spec`` -> ``pogema_bridge``), soft
collisions, ``on_target='nothing'``, 128 steps. Variants: bare greedy, full STEAM and each module
alone (plus optional extra rows). Reports mean +- 95% CI (normal approx.) of CSR, ISR, makespan, SoC,
the paired ISR difference against the bare policy, and STEAM's own counters (points per update,
pairs never formed (``unpaired``: more than ``pair_group`` agents on one cell at one offset), overflow
beyond K, re-routed / delayed agents per update, moves per agent-step).

Also measures the vertex-cover approximation gap: residual (and, to get bigger graphs, all)
conflict graphs recorded along the full-STEAM trajectories, jitted cover vs scipy MILP.

Usage:
  python experiments/studies/steam_ablation.py [--episodes 64] [--cells bmaze-48,bmaze-64,wh-128,wh-192]
      [--extra] [--cover-episodes 4] [--out experiments/results/steam_ablation.json]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from steam_jax import cost2go, env, maps, report, runner
from steam_jax.evaluation import EpisodeSpec, mean_ci, stack_tasks, task_for_spec
from steam_jax.policies.greedy import make_greedy_policy
from steam_jax.steam import FIXED_BUFFERS, SteamConfig, congestion_update, make_params, wrap
from steam_jax.steam.vertex_cover import milp_cover_size

VARIANTS = {
    "greedy": None,
    "+STEAM": SteamConfig.paper(**FIXED_BUFFERS),
    "+S only": SteamConfig.paper(**FIXED_BUFFERS, temporal=False, emergent=False),
    "+T only": SteamConfig.paper(**FIXED_BUFFERS, spatial=False, emergent=False),
    "+E only": SteamConfig.paper(**FIXED_BUFFERS, spatial=False, temporal=False),
}
EXTRA = {
    "+STEAM swap": SteamConfig.paper(**FIXED_BUFFERS, detect_swaps=True),
    "+STEAM tie0.5": SteamConfig.paper(**FIXED_BUFFERS, tie_margin=0.5),
    "+T only (all points)": SteamConfig.paper(**FIXED_BUFFERS, spatial=False, emergent=False, temporal_points="all"),
}


def cell_specs(cell: str, episodes: int) -> list[EpisodeSpec]:
    kind, n = cell.split("-")
    n = int(n)
    if kind == "bmaze":
        m = maps.benchmark_maps("mazes")
        names = sorted(m)[:episodes]
        return [EpisodeSpec(k, m[k], n, 0) for k in names]
    if kind == "wh":
        m = maps.benchmark_maps("warehouse")["wfi_warehouse"]
        return [EpisodeSpec("wfi_warehouse", m, n, s) for s in range(episodes)]
    raise ValueError(f"unknown cell {cell!r}")


def run_variant(env_cfg, policy, tasks, record=False):
    fn = jax.jit(partial(runner.batch_rollout, env_cfg, policy, record=record))
    keys = jax.random.split(jax.random.PRNGKey(0), tasks.starts.shape[0])
    t0 = time.perf_counter()
    out = fn(policy.params, tasks, keys)
    jax.block_until_ready(out.metrics)
    return out, time.perf_counter() - t0


def fmt(v):
    m, c = mean_ci(v)
    return report.format_mean_ci((m, c), 3 if abs(m) < 10 else 1)


def cover_gap(env_cfg, tasks_list, out_rec, cfg, n_eps):
    """Recorded conflict graphs at every update step of ``n_eps`` episodes: jitted cover vs MILP."""
    rows = []
    for mode in ("residual", "all"):
        c = SteamConfig.paper(**{**FIXED_BUFFERS, "max_points": cfg.max_points}, spatial=False, emergent=False,
                              temporal_points=mode, cover_exact_limit=cfg.cover_exact_limit)
        upd = jax.jit(lambda o: congestion_update(c, make_params(c), o))
        sizes, opt, exact_flags, nodes = [], [], [], []
        for e in range(n_eps):
            t = tasks_list[e]
            pos = np.asarray(out_rec.positions[e])
            fields = cost2go.distance_fields(t.obstacles, t.goals[:, 0])
            for step in range(0, env_cfg.max_episode_steps, cfg.update_interval):
                o = runner.observation(
                    env.reset(env_cfg, t).replace(positions=jnp.asarray(pos[step]), step=jnp.int32(step)),
                    fields, jnp.zeros((pos.shape[1],), jnp.int32))
                u = upd(o)
                res = np.asarray(u["residual"])
                edges = np.asarray(u["points"].agents)[res]
                if len(edges) == 0:
                    continue
                sizes.append(int(np.asarray(u["cover"]).sum()))
                opt.append(milp_cover_size(edges, pos.shape[1]))
                exact_flags.append(bool(u["cover_exact"]))
                nodes.append(len(np.unique(edges)))
        if sizes:
            sizes, opt = np.array(sizes), np.array(opt)
            rows.append(f"| {mode} | {len(sizes)} | {np.mean(nodes):.1f} / {np.max(nodes)} | "
                        f"{np.mean(exact_flags):.3f} | {np.mean(sizes == opt):.3f} | {np.max(sizes - opt)} | "
                        f"{np.sum(sizes) / np.sum(opt):.4f} |")
        else:
            rows.append(f"| {mode} | 0 | - | - | - | - | - |")
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--cells", default="bmaze-48,bmaze-64,wh-128,wh-192")
    ap.add_argument("--extra", action="store_true", help="also run the extra variants")
    ap.add_argument("--only-extra", action="store_true")
    ap.add_argument("--cover-episodes", type=int, default=4)
    ap.add_argument("--out", default=None, help="write raw per-episode metrics as JSON")
    args = ap.parse_args()
    env_cfg = env.EnvConfig(collision_system="soft", on_target="nothing", max_episode_steps=128)
    greedy = make_greedy_policy(beta=2.0)
    variants = dict(VARIANTS)
    if args.extra:
        variants.update(EXTRA)
    if args.only_extra:
        variants = {"greedy": None, **EXTRA}
    print(f"# steam_ablation  {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}  cpus={os.cpu_count()} "
          f"jax={jax.__version__} backend={jax.default_backend()}  episodes/cell={args.episodes}  loadavg={os.getloadavg()}")
    raw = {}
    cover_rows = []
    for cell in args.cells.split(","):
        specs = cell_specs(cell, args.episodes)
        tlist = [task_for_spec(s, env_cfg) for s in specs]
        tasks = stack_tasks(tlist)
        print(f"\n## {cell}: {len(specs)} episodes, map {tuple(tasks.obstacles.shape[1:])} (padded)", flush=True)
        print("| variant | CSR | ISR | ISR - greedy (paired) | makespan | SoC | moves/agent-step | points/update "
              "| unpaired/update | overflow/update | rerouted/update | delayed/update | wall s |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        base_isr = None
        for name, cfg in variants.items():
            pol = greedy if cfg is None else wrap(greedy, cfg)
            record = cfg is not None and name == "+STEAM" and args.cover_episodes > 0
            out, wall = run_variant(env_cfg, pol, tasks, record=record)
            m = jax.tree.map(np.asarray, out.metrics)
            n = tasks.starts.shape[1]
            isr = m["ISR"]
            if base_isr is None:
                base_isr = isr
            mv = m["moves"] / (n * np.maximum(m["steps"], 1))
            if cfg is not None and cfg.needs_update:
                d = jax.tree.map(np.asarray, out.policy_state.diag)
                nu = np.maximum(d.num_updates, 1)
                extra = (f"{np.mean(d.total_points / nu):.1f} | {np.mean(d.total_unpaired / nu):.2f} | "
                         f"{np.mean(d.total_overflow / nu):.1f} | "
                         f"{np.mean(d.total_rerouted / nu):.1f} | {np.mean(d.total_delayed / nu):.2f}")
            else:
                extra = "- | - | - | - | -"
            print(f"| {name} | {fmt(m['CSR'])} | {fmt(isr)} | {fmt(isr - base_isr)} | {fmt(m['makespan'])} | "
                  f"{fmt(m['SoC'])} | {np.mean(mv):.4f} | {extra} | {wall:.0f} |", flush=True)
            raw[f"{cell}/{name}"] = {k: v.tolist() for k, v in m.items()}
            if record:
                cover_rows += [f"| {cell} " + r for r in cover_gap(env_cfg, tlist, out, cfg, args.cover_episodes)]
    if cover_rows:
        print("\n## Vertex cover on recorded conflict graphs (jitted cover vs scipy MILP)")
        print("| cell | temporal set | graphs | vertices mean / max | exact flag | optimal | max gap | size ratio |")
        print("|---|---|---|---|---|---|---|---|")
        print("\n".join(cover_rows))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(raw, f)


if __name__ == "__main__":
    main()
