"""STEAM fidelity options (studies/steam_fidelity.md) measured with the greedy (argmax) policy, paired by episode.

Each cell runs every chosen variant on the same episodes with the same per-episode PRNG key; the
table reports mean ± 95% CI (normal approximation) and each variant's difference from the
``--ref`` variant on the same episode (paired). STEAM's own counters are per congestion-aware update.

Cells (as in experiments/studies/steam_ablation.py): ``bmaze-N`` = the first E benchmark mazes, seed 0;
``wh-N`` = ``wfi_warehouse``, seeds 0..E-1. Soft collisions, 128 steps, ``--on-target nothing``
(metric ISR) or ``restart`` (lifelong; metric avg_throughput).

    python experiments/studies/steam_fidelity.py --cells bmaze-32,bmaze-48,wh-96 --episodes 16 \
        --variants old,greedy,parked-exclude,H-full,field-exit,H-full+exit --ref old
    python experiments/studies/steam_fidelity.py --on-target restart --variants greedy,STEAM --ref greedy
    # the same with the MAPF-GPT checkpoint (sampled actions, its default; bf16 compute)
    python experiments/studies/steam_fidelity.py --policy mapf-gpt --dtype bfloat16 --on-target restart \
        --variants base,STEAM --episodes 32

``--policy mapf-gpt`` (default checkpoint unless ``--checkpoint``) samples at temperature 1 unless
``--action-mode argmax``; the per-episode keys are the same for every variant, so sampled runs stay
paired. Its results are stored under keys prefixed with the policy, dtype and action mode.

Variants: every key of VARIANTS (``greedy`` = no STEAM; ``old`` = the defaults before that study, H = 16
and the 'enter' field; the others change one option of ``old``, except ``STEAM*``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from functools import partial
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from steam_ablation import cell_specs  # noqa: E402

from steam_jax import env, report, runner  # noqa: E402
from steam_jax.evaluation import mean_ci, stack_tasks, task_for_spec  # noqa: E402
from steam_jax.policies.greedy import make_greedy_policy  # noqa: E402
from steam_jax.steam import FIXED_BUFFERS, SteamConfig, wrap  # noqa: E402

BASE = SteamConfig.paper(**FIXED_BUFFERS, horizon=16, corrected_field="enter")  # the defaults before the study
VARIANTS = {
    "greedy": None,  # no STEAM (the name is historical: the base policy, whichever --policy is)
    "base": None,
    "STEAM": SteamConfig.paper(**FIXED_BUFFERS),  # the defaults the study chose (horizon 'full', 'exit' field, parked 'include')
    "STEAM-parked-exclude": SteamConfig.paper(**FIXED_BUFFERS, parked_agents="exclude"),
    "old": BASE,
    "parked-exclude": dataclasses.replace(BASE, parked_agents="exclude"),
    "H-full": dataclasses.replace(BASE, horizon="full"),
    "field-exit": dataclasses.replace(BASE, corrected_field="exit"),
    "H-full+exit": dataclasses.replace(BASE, horizon="full", corrected_field="exit"),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", default="bmaze-32,bmaze-48,wh-96")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--variants", default="greedy,STEAM")
    ap.add_argument("--ref", default=None, help="paired reference variant (default: the first)")
    ap.add_argument("--on-target", default="nothing", choices=["nothing", "restart"])
    ap.add_argument("--out", default=None, help="per-episode metrics of every finished variant (JSON; a rerun resumes)")
    ap.add_argument("--policy", default="greedy", choices=["greedy", "mapf-gpt"])
    ap.add_argument("--checkpoint", default=None, help="MAPF-GPT checkpoint (default: the shipped one)")
    ap.add_argument("--dtype", default=None, choices=["float32", "bfloat16"], help="MAPF-GPT compute dtype")
    ap.add_argument("--action-mode", default=None, choices=["argmax", "sample"], help="default: the policy's own")
    args = ap.parse_args(argv)
    if args.policy == "greedy" and (args.checkpoint or args.dtype):
        raise SystemExit("--checkpoint / --dtype are for --policy mapf-gpt")
    names = args.variants.split(",")
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    ref = args.ref or names[0]
    if ref not in names:
        raise SystemExit(f"--ref {ref!r} is not among --variants")
    metric = "ISR" if args.on_target == "nothing" else "avg_throughput"
    env_cfg = env.EnvConfig(collision_system="soft", on_target=args.on_target, max_episode_steps=128)
    if args.policy == "greedy":
        greedy, prefix = make_greedy_policy(beta=2.0), ""
    else:
        from steam_jax.policies.registry import make_policy

        greedy = make_policy("mapf-gpt", checkpoint=args.checkpoint, max_episode_steps=128, dtype=args.dtype)
        ck = Path(args.checkpoint).name if args.checkpoint else "default"
        prefix = f"mapf-gpt:{ck}:{args.dtype or 'float32'}:"
    mode = args.action_mode or greedy.default_action_mode
    if args.policy != "greedy" or mode != "argmax":
        prefix += f"{mode}:"
    print(f"# steam_fidelity {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} cpus={os.cpu_count()} "
          f"jax={jax.__version__} episodes/cell={args.episodes} on_target={args.on_target} policy={args.policy} "
          f"actions={mode} dtype={args.dtype or 'float32'} "
          f"loadavg={tuple(round(x, 1) for x in os.getloadavg())}", flush=True)
    raw = json.loads(Path(args.out).read_text()) if args.out and Path(args.out).exists() else {}
    for cell in args.cells.split(","):
        specs = cell_specs(cell, args.episodes)
        tasks = stack_tasks([task_for_spec(s, env_cfg) for s in specs])
        keys = jax.random.split(jax.random.PRNGKey(0), len(specs))
        n = tasks.starts.shape[1]
        print(f"\n## {cell}: {len(specs)} episodes, {n} agents, map {tuple(tasks.obstacles.shape[1:])}", flush=True)
        print(f"| variant | {metric} | {metric} − {ref} (paired) | SoC | points/update | unpaired/update | "
              "overflow/update | rerouted/update | delayed/update | wall s |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        # the reference first, so every row can be paired as soon as it is done
        for name in [ref] + [v for v in names if v != ref]:
            rkey = f"{prefix}{args.on_target}/{cell}/{args.episodes}/{name}"
            if rkey in raw:  # finished by an earlier (interrupted) run: same episodes, same keys
                m, wall = {k: np.asarray(v) for k, v in raw[rkey].items()}, float("nan")
            else:
                cfg = VARIANTS[name]
                pol = greedy if cfg is None else wrap(greedy, dataclasses.replace(cfg, on_target=args.on_target))
                fn = jax.jit(partial(runner.batch_rollout, env_cfg, pol, action_mode=mode))
                t0 = time.perf_counter()
                out = fn(pol.params, tasks, keys)
                jax.block_until_ready(out.metrics)
                wall = time.perf_counter() - t0
                m = jax.tree.map(np.asarray, out.metrics)
                if cfg is not None and cfg.needs_update:
                    d = jax.tree.map(np.asarray, out.policy_state.diag)
                    nu = np.maximum(d.num_updates, 1)
                    m = {**m, "points_per_update": d.total_points / nu, "unpaired_per_update": d.total_unpaired / nu,
                         "overflow_per_update": d.total_overflow / nu, "rerouted_per_update": d.total_rerouted / nu,
                         "delayed_per_update": d.total_delayed / nu}
                raw[rkey] = {k: np.asarray(v).tolist() for k, v in m.items()}
                if args.out:  # every finished variant is kept at once, so an interrupted run resumes
                    tmp = args.out + ".tmp"
                    Path(tmp).write_text(json.dumps(raw))
                    os.replace(tmp, args.out)
            base = np.asarray(raw[f"{prefix}{args.on_target}/{cell}/{args.episodes}/{ref}"][metric])
            mm, mc = mean_ci(m[metric])
            dm, dc = mean_ci(m[metric] - base)
            sm, sc = mean_ci(m["SoC"]) if "SoC" in m else (float("nan"), float("nan"))
            cols = ("points_per_update", "unpaired_per_update", "overflow_per_update", "rerouted_per_update",
                    "delayed_per_update")
            c = " | ".join(f"{np.mean(m[k]):.2f}" for k in cols) if cols[0] in m else "- | - | - | - | -"
            print(f"| {name} | {report.format_mean_ci((mm, mc))} | {report.format_diff((dm, dc))} | "
                  f"{report.format_mean_ci((sm, sc), 0)} | {c} | {wall:.0f} |", flush=True)


if __name__ == "__main__":
    main()
