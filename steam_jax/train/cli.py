"""``steam-jax data`` and ``steam-jax train`` sub-commands (wired into steam_jax/cli.py by the lead).

Usage::

    parser = argparse.ArgumentParser(prog="steam-jax"); sub = parser.add_subparsers(dest="command")
    add_data_parser(sub); add_train_parser(sub)
    args = parser.parse_args(); args.func(args)
"""

from __future__ import annotations

import argparse
import json
import sys


def _data_config(args):
    from steam_jax.train.data import DataConfig

    return DataConfig(maps_per_shard=args.maps_per_shard, maze_fraction=args.maze_fraction,
                      agents=tuple(args.agents), tasks_per_map=args.tasks_per_map,
                      map_seed_offset=args.map_seed_offset, time_limit=args.time_limit,
                      expert_seed=args.expert_seed, shuffle_seed=args.shuffle_seed)


def cmd_data(args) -> int:
    from steam_jax._io import check_writable
    from steam_jax.train.data import generate_dataset

    try:
        check_writable(args.out, directory=True)  # in seconds, before any expert runs
        cfg = _data_config(args)
        m = generate_dataset(args.out, cfg, budget=args.budget, workers=args.workers,
                             max_shards=args.max_shards, progress=not args.quiet)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: m[k] for k in ("num_samples", "num_instances", "num_solved", "num_unsolved",
                                        "num_invalid", "label_counts")} | {"shards": len(m["shards"])}))
    return 0


def add_data_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``data``: generate expert imitation shards (resumable: rerun the same command)."""
    p = subparsers.add_parser("data", help="generate MAPF-GPT imitation data (LaCAM expert, sharded npz + manifest)")
    p.add_argument("--out", required=True, help="dataset directory (shards + manifest.json)")
    p.add_argument("--budget", type=int, required=True, help="stop once the dataset holds this many samples")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (one shard each)")
    p.add_argument("--max-shards", type=int, default=None, help="never build more than this many shards")
    p.add_argument("--maps-per-shard", type=int, default=4)
    p.add_argument("--maze-fraction", type=float, default=0.9)
    p.add_argument("--agents", type=int, nargs="+", default=[16, 24, 32])
    p.add_argument("--tasks-per-map", type=int, default=1)
    p.add_argument("--map-seed-offset", type=int, default=128,
                   help="map j uses seed offset+j (>=128: seeds 0..127 are the benchmark); use a disjoint "
                        "range for validation, e.g. 1000000")
    p.add_argument("--time-limit", type=float, default=10.0, help="expert seconds per instance")
    p.add_argument("--expert-seed", type=int, default=0)
    p.add_argument("--shuffle-seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_data)
    return p


def _train_config(args):
    from steam_jax.policies.mapf_gpt.model import CONFIGS
    from steam_jax.train.trainer import TrainConfig

    size = {}
    if args.model:
        c = CONFIGS[args.model]
        size = {"n_layer": c.n_layer, "n_head": c.n_head, "n_embd": c.n_embd}
    else:
        size = {"n_layer": args.n_layer, "n_head": args.n_head, "n_embd": args.n_embd}
    return TrainConfig(**size, batch_size=args.batch_size, micro_batch=args.micro_batch, lr=args.lr,
                       min_lr_ratio=args.min_lr_ratio, warmup_iters=args.warmup_iters, max_iters=args.max_iters,
                       weight_decay=args.weight_decay, grad_clip=args.grad_clip, dtype=args.dtype,
                       data_seed=args.data_seed, param_seed=args.param_seed, eval_every=args.eval_every,
                       eval_samples=args.eval_samples, eval_batch=args.eval_batch, ckpt_every_s=args.ckpt_every_s)


def cmd_train(args) -> int:
    from steam_jax._io import check_writable
    from steam_jax.train.trainer import train

    try:
        check_writable(args.out, directory=True)  # in seconds, before any data is loaded or compiled
        cfg = _train_config(args)
        out = train(cfg, args.data, args.out, val_dir=args.val, resume=args.resume, resume_from=args.resume_from,
                    allow_changes=tuple(args.allow_change or ()), stop_step=args.stop_step,
                    time_budget_s=args.time_budget, progress=not args.quiet)
    except ValueError as e:  # includes CheckpointMismatchError
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(out))
    return 0


def add_train_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``train``: imitation training with periodic checkpoints; ``--resume`` continues exactly."""
    p = subparsers.add_parser("train", help="train MAPF-GPT by imitation (optax AdamW, MAPF-GPT recipe)")
    p.add_argument("--data", required=True, help="training dataset directory")
    p.add_argument("--val", default=None, help="validation dataset directory (held-out instances)")
    p.add_argument("--out", required=True, help="run directory (train_state.msgpack, policy.msgpack, log.jsonl, loss.png)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/train_state.msgpack (same hyper-parameters)")
    p.add_argument("--resume-from", default=None,
                   help="continue from this train_state.msgpack (e.g. the shipped one in checkpoints/); writes to OUT")
    p.add_argument("--allow-change", action="append", choices=["max_iters", "lr", "min_lr_ratio", "warmup_iters",
                   "weight_decay", "grad_clip", "dtype"],
                   help="on resume, let this field differ from the checkpoint (e.g. max_iters to train longer); "
                        "the run is then no longer bit-identical to the original schedule")
    p.add_argument("--model", choices=["2M", "6M", "85M"], default=None, help="official size (overrides --n-*)")
    p.add_argument("--n-layer", type=int, default=3)
    p.add_argument("--n-head", type=int, default=4)
    p.add_argument("--n-embd", type=int, default=128)
    p.add_argument("--batch-size", type=int, default=64, help="samples per optimiser step")
    p.add_argument("--micro-batch", type=int, default=32, help="samples per accumulation micro-batch")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--min-lr-ratio", type=float, default=0.1)
    p.add_argument("--warmup-iters", type=int, default=30)
    p.add_argument("--max-iters", type=int, default=800, help="schedule length (cosine ends here)")
    p.add_argument("--weight-decay", type=float, default=0.1)
    p.add_argument("--grad-clip", type=float, default=1.0)
    p.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--param-seed", type=int, default=0)
    p.add_argument("--eval-every", type=int, default=60)
    p.add_argument("--eval-samples", type=int, default=1024)
    p.add_argument("--eval-batch", type=int, default=128)
    p.add_argument("--ckpt-every-s", type=float, default=240.0)
    p.add_argument("--stop-step", type=int, default=None, help="stop after this step (schedule unchanged)")
    p.add_argument("--time-budget", type=float, default=None, help="stop (and checkpoint) after this many seconds")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_train)
    return p
