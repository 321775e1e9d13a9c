"""The ``steam-jax`` training commands, registered by ``steam_jax/cli.py`` through :func:`add_parsers`:
``data`` / ``train`` (MAPF-GPT), ``finetune`` (DDG rounds), ``data-primal2`` /
``data-primal2-recovery`` / ``train-primal2`` (PRIMAL2).

One plumbing layer: a config's flags are made from its dataclass fields (``--batch-size`` for
``batch_size``, the type from the annotation, tuples as lists, the command's own default where it
differs from the config's) and read back into the config; the data, resume and run-control flags are
shared groups; every command checks ``--out`` is writable before any compute, reports a ValueError as
one error line with exit 2, and prints its result as one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys

DTYPES = ("bfloat16", "float32")
#: the choices of a config field, by name (the same in every config that has it)
CHOICES = {"dtype": DTYPES, "rollout_dtype": DTYPES, "optimizer": ("nadam", "adam"), "action_mode": ("argmax", "sample"),
           "replay_on_target": ("finish", "nothing"), "val_on_target": ("nothing", "finish"),
           "detector": ("gap", "progress")}
_TYPES = {"int": int, "float": float, "str": str}


def parse_lanes(text: str):
    """'8x2,16x1' -> ((8, 2), (16, 1)): agents x lanes per group of ``train-primal2 --lanes``."""
    try:
        out = []
        for part in text.split(","):
            n, lanes = part.lower().split("x")
            out.append((int(n), int(lanes)))
        return tuple(out)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--lanes expects NxL[,NxL...] (agents x lanes), e.g. 8x2,16x1; got {text!r}")


# ----------------------------------------------------------------------------- plumbing


def _command(fn):
    """A training command: ``--out`` checked writable first (in seconds, before any data is loaded,
    expert run or program compiled); a ValueError (CheckpointMismatchError included) is one error
    line and exit 2; the result dict is printed as one JSON line."""

    @functools.wraps(fn)
    def cmd(args) -> int:
        from steam_jax._io import check_writable

        try:
            check_writable(args.out, directory=True)
            out = fn(args)
        except ValueError as e:
            print(f"steam-jax: error: {e}", file=sys.stderr)
            return 2
        print(json.dumps(out))
        return 0

    return cmd


def config_flags(p, cls, fields, *, defaults=None, helps=None, stored: bool = False) -> None:
    """``--field-name`` flags for ``fields`` of the config dataclass ``cls``. ``defaults``: the
    command's own defaults (else the config's); ``stored``: every default is None (the caller fills
    in a stored run's values, else the config's, which the help shows)."""
    known = {f.name: f for f in dataclasses.fields(cls)}
    defaults, helps = defaults or {}, helps or {}
    for name in fields:
        f = known[name]
        default = defaults.get(name, f.default)
        kw = {"help": helps.get(name)}
        if name == "lanes":
            kw["type"] = parse_lanes
        elif isinstance(default, tuple):
            kw.update(type=int, nargs="+")
            default = list(default)
        elif name in CHOICES:
            kw["choices"] = CHOICES[name]
        else:
            kw["type"] = _TYPES[f.type if isinstance(f.type, str) else f.type.__name__]
        if stored:
            kw["help"] = f"{kw['help'] or ''} (default {f.default})".strip()
            default = None
        p.add_argument("--" + name.replace("_", "-"), dest=name, default=default, **kw)


def config_from(args, cls, fields, **values):
    """The config ``cls`` from the flags of ``fields`` (and ``values``)."""
    return cls(**{name: getattr(args, name) for name in fields}, **values)


def _generation_flags(p, unit: str) -> None:
    p.add_argument("--out", required=True, help="dataset directory (shards + manifest.json)")
    p.add_argument("--budget", type=int, required=True, help=f"stop once the dataset holds this many {unit}")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (one shard each)")
    p.add_argument("--max-shards", type=int, default=None, help="never build more than this many shards")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _training_flags(p, *, what: str, files: str, allow) -> None:
    """``--data`` / ``--val`` / ``--out``, the resume flags and the run control of a trainer."""
    p.add_argument("--data", required=True, help=f"a {what} dataset directory (training shards)")
    p.add_argument("--val", default=None, help=f"a held-out {what} dataset (validation loss)")
    p.add_argument("--out", required=True, help=f"run directory ({files})")
    p.add_argument("--resume", action="store_true", help="continue from OUT/train_state.msgpack (same hyper-parameters)")
    p.add_argument("--resume-from", default=None,
                   help="continue from this train_state.msgpack (e.g. the shipped one in checkpoints/); writes to OUT")
    p.add_argument("--allow-change", action="append", choices=allow,
                   help=f"on resume, let this field differ from the checkpoint (e.g. {allow[0]} to train longer); "
                        "the run is then no longer bit-identical to the original schedule")
    p.add_argument("--stop-step", type=int, default=None, help="stop after this step (schedule unchanged)")
    p.add_argument("--time-budget", type=float, default=None, help="stop (and checkpoint) after this many seconds")
    p.add_argument("--quiet", action="store_true")


def _train(train_fn, cfg, args, **kw) -> dict:
    return train_fn(cfg, args.data, args.out, val_dir=args.val, resume=args.resume, resume_from=args.resume_from,
                    allow_changes=tuple(args.allow_change or ()), stop_step=args.stop_step,
                    time_budget_s=args.time_budget, progress=not args.quiet, **kw)


def _model_flags(p) -> None:
    p.add_argument("--model", choices=["2M", "6M", "85M"], default=None, help="official size (overrides --n-*)")
    p.add_argument("--n-layer", type=int, default=3)
    p.add_argument("--n-head", type=int, default=4)
    p.add_argument("--n-embd", type=int, default=128)


def _model_size(args) -> dict:
    if args.model:
        from steam_jax.policies.mapf_gpt.model import CONFIGS

        c = CONFIGS[args.model]
        return {"n_layer": c.n_layer, "n_head": c.n_head, "n_embd": c.n_embd}
    return {"n_layer": args.n_layer, "n_head": args.n_head, "n_embd": args.n_embd}


def _dataset_summary(kind, m: dict) -> dict:
    return {key: m[key] for key, _, _ in kind.totals} | {"shards": len(m["shards"])}


# ----------------------------------------------------------------------------- MAPF-GPT

DATA_FIELDS = ("maps_per_shard", "maze_fraction", "agents", "tasks_per_map", "map_seed_offset", "time_limit",
               "expert_seed", "shuffle_seed")
DATA_HELP = {"map_seed_offset": "map j uses seed offset+j (>=128: seeds 0..127 are the benchmark); use a disjoint "
                                "range for validation, e.g. 1000000",
             "time_limit": "expert seconds per instance"}
TRAIN_FIELDS = ("batch_size", "micro_batch", "lr", "min_lr_ratio", "warmup_iters", "max_iters", "weight_decay",
                "grad_clip", "dtype", "data_seed", "param_seed", "eval_every", "eval_samples", "eval_batch", "ckpt_every_s")
#: the command's defaults that are not TrainConfig's (a CPU-sized run)
TRAIN_DEFAULTS = {"batch_size": 64, "lr": 1e-3, "warmup_iters": 30, "max_iters": 800, "eval_every": 60,
                  "eval_samples": 1024, "ckpt_every_s": 240.0}
TRAIN_HELP = {"batch_size": "samples per optimiser step", "micro_batch": "samples per accumulation micro-batch",
              "max_iters": "schedule length (cosine ends here)"}


@_command
def cmd_data(args) -> dict:
    from steam_jax.train import data

    m = data.generate_dataset(args.out, config_from(args, data.DataConfig, DATA_FIELDS), budget=args.budget,
                              workers=args.workers, max_shards=args.max_shards, progress=not args.quiet)
    return _dataset_summary(data.KIND, m)


def add_data_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``data``: generate expert imitation shards (resumable: rerun the same command)."""
    from steam_jax.train.data import DataConfig

    p = subparsers.add_parser("data", help="generate MAPF-GPT imitation data (LaCAM expert, sharded npz + manifest)")
    _generation_flags(p, "samples")
    config_flags(p, DataConfig, DATA_FIELDS, helps=DATA_HELP)
    p.set_defaults(func=cmd_data)
    return p


def _train_config(args):
    from steam_jax.train.trainer import TrainConfig

    return config_from(args, TrainConfig, TRAIN_FIELDS, **_model_size(args))


@_command
def cmd_train(args) -> dict:
    from steam_jax.train.trainer import train

    return _train(train, _train_config(args), args)


def add_train_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``train``: imitation training with periodic checkpoints; ``--resume`` continues exactly."""
    from steam_jax.train.trainer import TrainConfig

    p = subparsers.add_parser("train", help="train MAPF-GPT by imitation (optax AdamW, MAPF-GPT recipe)")
    _training_flags(p, what="`steam-jax data`", files="train_state.msgpack, policy.msgpack, log.jsonl, loss.png",
                    allow=["max_iters", "lr", "min_lr_ratio", "warmup_iters", "weight_decay", "grad_clip", "dtype"])
    _model_flags(p)
    config_flags(p, TrainConfig, TRAIN_FIELDS, defaults=TRAIN_DEFAULTS, helps=TRAIN_HELP)
    p.set_defaults(func=cmd_train)
    return p


# ----------------------------------------------------------------------------- DDG fine-tuning

FINETUNE_HELP = {
    "episodes_per_round": "training episodes rolled out per round (fresh maps each round)",
    "agents": "agent counts, cycled over a round's episodes",
    "map_seed_offset": "training map j uses generator seed OFFSET + j (>= 128, disjoint from the held-out maps)",
    "max_episode_steps": "episode length of rollouts and evaluation",
    "action_mode": "how the policy acts in rollouts and evaluation (sample = the official protocol)",
    "detector": "failure points: gap = the window the policy lost most over against the expert (MAPF-GPT-DDG); "
                "progress = the first window without cost-to-go progress",
    "window": "k: steps between expert probes (gap) or without progress (progress)",
    "min_gain": "gap: least loss (sum-of-costs steps) of a kept failure; progress: for solved episodes, least extra steps",
    "probe_refine_iters": "gap: LNS iterations on LaCAM's plan when the expert's cost is probed",
    "label_refine_iters": "LNS iterations on the labelled plan (0 = LaCAM's first plan, as the imitation data)",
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
#: the hyper-parameters of a start from a params-only checkpoint (a train state carries its own)
FINETUNE_TRAIN_FIELDS = ("batch_size", "micro_batch", "dtype", "warmup_iters")


def _ddg_config(args):
    """Flags given on the command line, on top of the run's stored config when ``--out`` holds a run
    (so ``--out RUN --rounds R`` alone resumes it), else on top of the ``DDGConfig`` defaults."""
    from pathlib import Path

    from steam_jax.train.ddg import DDGConfig
    from steam_jax.train.ddg.rounds import stored_config

    meta = Path(args.out) / "ddg.json"
    base = stored_config(json.loads(meta.read_text())) if meta.is_file() else DDGConfig().to_dict()
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(DDGConfig) if getattr(args, f.name) is not None}
    return DDGConfig.from_dict({**base, **given})


@_command
def cmd_finetune(args) -> dict:
    from steam_jax.train.ddg import run_ddg
    from steam_jax.train.trainer import TrainConfig

    tc = config_from(args, TrainConfig, FINETUNE_TRAIN_FIELDS, **_model_size(args)) if args.init_checkpoint else None
    out = run_ddg(_ddg_config(args), args.out, rounds=args.rounds, init_train_state=args.init_train_state,
                  init_checkpoint=args.init_checkpoint, train_config=tc, old_data=args.old_data,
                  time_budget_s=args.time_budget, ckpt_every_s=args.ckpt_every_s, progress=not args.quiet)
    last = out["curve"][-1] if out["curve"] else {}
    return {"completed_round": out["completed_round"], "best": out["best"],
            "last": {k: last.get(k) for k in ("round", "CSR", "ISR", "expert_samples_total", "cpu_hours_total")}}


def add_finetune_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``finetune``: DDG-style active fine-tuning rounds (resumable: rerun the same command).

    Every ``DDGConfig`` field is a flag; one not given takes the run's stored value when ``--out`` holds
    a run, else the ``DDGConfig`` default, so rerunning the command, or just ``--out RUN --rounds R``,
    resumes the run exactly; a larger ``--rounds`` adds rounds; a flag that contradicts the stored run
    is refused, naming the field."""
    from steam_jax.train.ddg import DDGConfig
    from steam_jax.train.trainer import TrainConfig

    p = subparsers.add_parser("finetune", help="active fine-tuning of MAPF-GPT on its own failures "
                              "(MAPF-GPT-DDG style; docs/training.md)")
    p.add_argument("--out", required=True, help="run directory (resumed when it holds a run)")
    p.add_argument("--rounds", type=int, required=True, help="finished fine-tuning rounds to reach")
    p.add_argument("--init-train-state", default=None,
                   help="start from this train state (e.g. checkpoints/mapf-gpt-2l64-cpu.train_state.msgpack)")
    p.add_argument("--init-checkpoint", default=None,
                   help="or from a policy checkpoint (params only; fresh AdamW), with the size/batch flags below")
    p.add_argument("--old-data", default=None, help="the base imitation dataset mixed in (pinned at the first call)")
    p.add_argument("--time-budget", type=float, default=None, help="stop after this many seconds (resumable)")
    p.add_argument("--ckpt-every-s", type=float, default=None, help="trainer checkpoint cadence override")
    p.add_argument("--quiet", action="store_true")
    config_flags(p.add_argument_group("DDG configuration (stored in RUN/ddg.json; a resumed run must match)"),
                 DDGConfig, [f.name for f in dataclasses.fields(DDGConfig)], helps=FINETUNE_HELP, stored=True)
    t = p.add_argument_group("model / batch for --init-checkpoint (a train state carries its own)")
    _model_flags(t)
    config_flags(t, TrainConfig, FINETUNE_TRAIN_FIELDS, defaults=TRAIN_DEFAULTS,
                 helps={"warmup_iters": "warmup of the fresh AdamW state"})
    p.set_defaults(func=cmd_finetune)
    return p


# ----------------------------------------------------------------------------- PRIMAL2

PRIMAL2_DATA_HELP = {"world_min": "PRIMAL2 world size range (inclusive)", "density_min": "PRIMAL2 density parameter range",
                     "walls_min": "wall-component range (inclusive)", "agents": "agent counts an episode may have",
                     "max_agent_fraction": "at most this share of a map's free cells holds agents",
                     "map_seed_offset": "episode j uses seeds [offset, j]; use a different offset for a validation set",
                     "time_limit": "expert seconds per episode", "refine_iters": "LNS iterations after LaCAM (0 = none)"}
PRIMAL2_TRAIN_FIELDS = ("lanes", "chunk_len", "replay_on_target", "optimizer", "lr", "warmup_steps", "lr_decay", "interaction_weight",
                        "grad_clip", "max_steps", "dtype", "data_seed", "param_seed", "val_every_s", "val_episodes",
                        "val_agents", "val_world", "val_max_steps", "val_on_target", "ckpt_every_s")
PRIMAL2_TRAIN_HELP = {
    "lanes": "agents x lanes per group, e.g. 8x2,16x1,32x1,64x1 (the default)",
    "chunk_len": "truncated-BPTT chunk length T",
    "replay_on_target": "replay the plans with arrived agents leaving the map (finish) or staying on their goals",
    "lr_decay": "lr / sqrt(1 + decay * step)",
    "interaction_weight": "loss weight of steps whose expert label does not lower the unit cost-to-go (1 = plain mean)",
    "val_every_s": "closed-loop validation period (<= 0: off)"}


@_command
def cmd_data_primal2(args) -> dict:
    from steam_jax.train import primal2_data as pd

    cfg = config_from(args, pd.Primal2DataConfig, [f.name for f in dataclasses.fields(pd.Primal2DataConfig)])
    m = pd.generate_dataset(args.out, cfg, budget=args.budget, workers=args.workers, max_shards=args.max_shards,
                            progress=not args.quiet)
    return _dataset_summary(pd.KIND, m)


def add_primal2_data_parser(subparsers) -> argparse.ArgumentParser:
    from steam_jax.train.primal2_data import Primal2DataConfig

    p = subparsers.add_parser("data-primal2", help="PRIMAL2 imitation data: LaCAM plans on PRIMAL2 mazes and "
                              "warehouses (sharded npz + manifest; rerun the same command to resume)")
    _generation_flags(p, "agent-steps")
    config_flags(p, Primal2DataConfig, [f.name for f in dataclasses.fields(Primal2DataConfig)], helps=PRIMAL2_DATA_HELP)
    p.set_defaults(func=cmd_data_primal2)
    return p


@_command
def cmd_recovery(args) -> dict:
    from steam_jax.train import primal2_data as pd
    from steam_jax.train.primal2_recovery import RecoveryConfig, generate_recovery_dataset

    base = pd.Primal2DataConfig.from_dict(pd.read_manifest(args.base)["config"])
    data = dataclasses.replace(base, map_seed_offset=args.map_seed_offset, episodes_per_shard=args.episodes_per_shard)
    rcfg = RecoveryConfig(data=data, max_steps=args.max_steps, window=args.window, min_gain=args.min_gain,
                          dtype=args.dtype, chunk=args.chunk, anchor=args.anchor)
    m = generate_recovery_dataset(args.out, args.checkpoint, args.base, rcfg, shards=args.shards, weight=args.weight,
                                  progress=not args.quiet)
    return {k: m[k] for k in ("num_samples", "num_recovery_samples", "num_episodes")} | {"shards": len(m["shards"])}


def add_recovery_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("data-primal2-recovery", help="on-policy PRIMAL2 data: expert plans from the "
                              "policy's own failure states, added to a base dataset (a union directory that "
                              "train-primal2 --data takes; rerun to resume)")
    p.add_argument("--checkpoint", required=True, help="the PRIMAL2 policy.msgpack whose failures are collected")
    p.add_argument("--base", required=True, help="the data-primal2 dataset the union starts from (its generator "
                   "config is used for the instances)")
    p.add_argument("--out", required=True, help="union dataset directory (base shards symlinked + recovery shards)")
    p.add_argument("--shards", type=int, required=True, help="recovery shards 0 .. K-1 to hold")
    p.add_argument("--episodes-per-shard", type=int, default=16, help="rollouts per shard")
    p.add_argument("--weight", type=int, default=1,
                   help="list each recovery shard this many times in the union manifest (visits per epoch)")
    p.add_argument("--map-seed-offset", type=int, default=100, help="instances' seeds (not the base's)")
    p.add_argument("--max-steps", type=int, default=256)
    p.add_argument("--window", type=int, default=32, help="failure window (steps)")
    p.add_argument("--min-gain", type=int, default=4)
    p.add_argument("--anchor", choices=["end", "start"], default="end",
                   help="start the recovery episode at the failure window's end (the jam) or its start")
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="bfloat16")
    p.add_argument("--chunk", type=int, default=16, help="episodes per jitted rollout call")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_recovery)
    return p


@_command
def cmd_train_primal2(args) -> dict:
    from steam_jax.train.primal2_trainer import Primal2TrainConfig, train

    return _train(train, config_from(args, Primal2TrainConfig, PRIMAL2_TRAIN_FIELDS), args, init_from=args.init_from)


def add_primal2_train_parser(subparsers) -> argparse.ArgumentParser:
    from steam_jax.train.primal2_trainer import Primal2TrainConfig

    p = subparsers.add_parser("train-primal2", help="train PRIMAL2 by imitation (truncated BPTT over per-agent "
                              "sequences; checkpoints every --ckpt-every-s; --resume continues exactly)")
    _training_flags(p, what="data-primal2", files="train_state.msgpack, policy.msgpack, log.jsonl, curve.png",
                    allow=["max_steps", "lr", "lr_decay", "warmup_steps", "grad_clip", "dtype", "beta1", "beta2", "eps"])
    p.add_argument("--init-from", default=None,
                   help="start a new run from this PRIMAL2 policy.msgpack (warm start: its params, a fresh optimiser)")
    config_flags(p, Primal2TrainConfig, PRIMAL2_TRAIN_FIELDS, helps=PRIMAL2_TRAIN_HELP)
    p.set_defaults(func=cmd_train_primal2)
    return p


def add_parsers(subparsers) -> None:
    """Register every training command."""
    for add in (add_data_parser, add_train_parser, add_finetune_parser, add_primal2_data_parser, add_recovery_parser,
                add_primal2_train_parser):
        add(subparsers)
