"""``steam-jax finetune``: active fine-tuning (steam_jax.train.ddg) from the command line.

Every ``DDGConfig`` field is a flag (``--episodes-per-round``, ``--window``, ...). A flag that is not
given takes the run's stored value when ``--out`` holds a run, else the ``DDGConfig`` default, so
rerunning the command, or just ``--out RUN --rounds R``, resumes the run exactly; a larger ``--rounds``
adds rounds; a flag that contradicts the stored run is refused, naming the field.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

_HELP = {
    "episodes_per_round": "training episodes rolled out per round (fresh maps each round)",
    "agents": "agent counts, cycled over a round's episodes",
    "map_seed_offset": "training map j uses generator seed OFFSET + j (>= 128, disjoint from the held-out maps)",
    "max_episode_steps": "episode length of rollouts and evaluation",
    "action_mode": "how the policy acts in rollouts and evaluation (sample = the official protocol)",
    "window": "k: steps without cost-to-go progress that make a stall or a deadlock",
    "min_gain": "solved episodes: keep a failure only if the policy needed this many more steps than the expert",
    "time_limit": "expert (LaCAM) seconds per failure",
    "label_steps": "expert steps labelled from each failure point (0 = the whole plan; DDG uses 32)",
    "workers": "expert processes",
    "steps_per_round": "fine-tuning optimiser steps per round",
    "lr": "constant fine-tuning learning rate",
    "new_fraction": "share of the aggregated expert samples in each round's training mix",
    "eval_episodes": "held-out maps per agent count",
    "eval_agents": "agent counts of the held-out evaluation",
    "eval_map_seed_offset": "held-out map j uses generator seed OFFSET + j",
    "rollout_dtype": "policy compute in rollouts and evaluation (bfloat16: ~5x cheaper on an AMX CPU)",
}


def _ddg_config(args):
    """Flags given on the command line, on top of the run's stored config when ``--out`` holds a run
    (so ``--out RUN --rounds R`` alone resumes it), else on top of the ``DDGConfig`` defaults."""
    from pathlib import Path

    from steam_jax.train.ddg import DDGConfig

    meta = Path(args.out) / "ddg.json"
    base = json.loads(meta.read_text())["ddg_config"] if meta.is_file() else DDGConfig().to_dict()
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(DDGConfig) if getattr(args, f.name) is not None}
    return DDGConfig.from_dict({**base, **given})


def _train_config(args):
    """Hyper-parameters for a start from a params-only checkpoint (a train state carries its own)."""
    from steam_jax.policies.mapf_gpt.model import CONFIGS
    from steam_jax.train.trainer import TrainConfig

    if args.model:
        c = CONFIGS[args.model]
        size = {"n_layer": c.n_layer, "n_head": c.n_head, "n_embd": c.n_embd}
    else:
        size = {"n_layer": args.n_layer, "n_head": args.n_head, "n_embd": args.n_embd}
    return TrainConfig(**size, batch_size=args.batch_size, micro_batch=args.micro_batch, dtype=args.dtype,
                       warmup_iters=args.warmup_iters)


def cmd_finetune(args) -> int:
    from steam_jax._io import check_writable
    from steam_jax.train.ddg import run_ddg

    try:
        check_writable(args.out, directory=True)
        cfg = _ddg_config(args)
        tc = _train_config(args) if args.init_checkpoint else None
        out = run_ddg(cfg, args.out, rounds=args.rounds, init_train_state=args.init_train_state,
                      init_checkpoint=args.init_checkpoint, train_config=tc, old_data=args.old_data,
                      time_budget_s=args.time_budget, ckpt_every_s=args.ckpt_every_s, progress=not args.quiet)
    except ValueError as e:  # includes CheckpointMismatchError
        print(f"error: {e}", file=sys.stderr)
        return 2
    last = out["curve"][-1] if out["curve"] else {}
    print(json.dumps({"completed_round": out["completed_round"], "best": out["best"],
                      "last": {k: last.get(k) for k in ("round", "CSR", "ISR", "expert_samples_total", "cpu_hours_total")}}))
    return 0


def add_finetune_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``finetune``: DDG-style active fine-tuning rounds (resumable: rerun the same command)."""
    from steam_jax.train.ddg import DDGConfig

    p = subparsers.add_parser("finetune", help="active fine-tuning of MAPF-GPT on its own failures "
                              "(MAPF-GPT-DDG style; docs/training.md)")
    p.add_argument("--out", required=True, help="run directory (resumed when it holds a run)")
    p.add_argument("--rounds", type=int, required=True, help="finished fine-tuning rounds to reach")
    p.add_argument("--init-train-state", default=None,
                   help="start from this train state (e.g. checkpoints/mapf-gpt-3l128-cpu.train_state.msgpack)")
    p.add_argument("--init-checkpoint", default=None,
                   help="or from a policy checkpoint (params only; fresh AdamW), with the size/batch flags below")
    p.add_argument("--old-data", default=None, help="the base imitation dataset mixed in (pinned at the first call)")
    p.add_argument("--time-budget", type=float, default=None, help="stop after this many seconds (resumable)")
    p.add_argument("--ckpt-every-s", type=float, default=None, help="trainer checkpoint cadence override")
    p.add_argument("--quiet", action="store_true")
    g = p.add_argument_group("DDG configuration (stored in RUN/ddg.json; a resumed run must match)")
    for f in dataclasses.fields(DDGConfig):
        flag = "--" + f.name.replace("_", "-")
        # default None: the run's stored value on resume, else the DDGConfig default (shown)
        kw = {"default": None, "help": f"{_HELP.get(f.name, '')} (default {f.default})".strip()}
        if isinstance(f.default, tuple):
            kw.update(type=int, nargs="+")
        elif f.name == "action_mode":
            kw.update(choices=["argmax", "sample"])
        elif f.name == "rollout_dtype":
            kw.update(choices=["float32", "bfloat16"])
        else:
            kw["type"] = type(f.default)
        g.add_argument(flag, dest=f.name, **kw)
    t = p.add_argument_group("model / batch for --init-checkpoint (a train state carries its own)")
    t.add_argument("--model", choices=["2M", "6M", "85M"], default=None)
    t.add_argument("--n-layer", type=int, default=3)
    t.add_argument("--n-head", type=int, default=4)
    t.add_argument("--n-embd", type=int, default=128)
    t.add_argument("--batch-size", type=int, default=64)
    t.add_argument("--micro-batch", type=int, default=32)
    t.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    t.add_argument("--warmup-iters", type=int, default=30, help="warmup of the fresh AdamW state")
    p.set_defaults(func=cmd_finetune)
    return p
