"""``steam-jax data-primal2`` and ``steam-jax train-primal2`` (registered in steam_jax/cli.py)."""

from __future__ import annotations

import argparse
import json
import sys


def _lanes(text: str):
    """'8x2,16x1' -> ((8, 2), (16, 1))."""
    try:
        out = []
        for part in text.split(","):
            n, l = part.lower().split("x")
            out.append((int(n), int(l)))
        return tuple(out)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--lanes expects NxL[,NxL...] (agents x lanes), e.g. 8x2,16x1; got {text!r}")


def cmd_data(args) -> int:
    from steam_jax._io import check_writable
    from steam_jax.train.primal2_data import Primal2DataConfig, generate_dataset

    try:
        check_writable(args.out, directory=True)  # in seconds, before any expert runs
        cfg = Primal2DataConfig(
            episodes_per_shard=args.episodes_per_shard, world_min=args.world_min, world_max=args.world_max,
            density_min=args.density_min, density_max=args.density_max, walls_min=args.walls_min,
            walls_max=args.walls_max, warehouse_fraction=args.warehouse_fraction, agents=tuple(args.agents),
            max_agent_fraction=args.max_agent_fraction, map_seed_offset=args.map_seed_offset,
            time_limit=args.time_limit, refine_iters=args.refine_iters, expert_seed=args.expert_seed,
            pad_to=args.pad_to)
        m = generate_dataset(args.out, cfg, budget=args.budget, workers=args.workers, max_shards=args.max_shards,
                             progress=not args.quiet)
    except ValueError as e:
        print(f"steam-jax: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: m[k] for k in ("num_samples", "num_episodes", "num_skipped", "num_unsolved", "num_invalid")}
                     | {"shards": len(m["shards"])}))
    return 0


def add_data_parser(subparsers) -> argparse.ArgumentParser:
    from steam_jax.train.primal2_data import Primal2DataConfig as D

    p = subparsers.add_parser("data-primal2", help="PRIMAL2 imitation data: LaCAM plans on PRIMAL2 mazes and "
                              "warehouses (sharded npz + manifest; rerun the same command to resume)")
    p.add_argument("--out", required=True, help="dataset directory")
    p.add_argument("--budget", type=int, required=True, help="stop once the dataset holds this many agent-steps")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (one shard each)")
    p.add_argument("--max-shards", type=int, default=None)
    p.add_argument("--episodes-per-shard", type=int, default=D.episodes_per_shard)
    p.add_argument("--world-min", type=int, default=D.world_min, help="PRIMAL2 world size range (inclusive)")
    p.add_argument("--world-max", type=int, default=D.world_max)
    p.add_argument("--density-min", type=float, default=D.density_min, help="PRIMAL2 density parameter range")
    p.add_argument("--density-max", type=float, default=D.density_max)
    p.add_argument("--walls-min", type=int, default=D.walls_min, help="wall-component range (inclusive)")
    p.add_argument("--walls-max", type=int, default=D.walls_max)
    p.add_argument("--warehouse-fraction", type=float, default=D.warehouse_fraction)
    p.add_argument("--agents", type=int, nargs="+", default=list(D.agents), help="agent counts an episode may have")
    p.add_argument("--max-agent-fraction", type=float, default=D.max_agent_fraction,
                   help="at most this share of a map's free cells holds agents")
    p.add_argument("--map-seed-offset", type=int, default=D.map_seed_offset,
                   help="episode j uses seeds [offset, j]; use a different offset for a validation set")
    p.add_argument("--time-limit", type=float, default=D.time_limit, help="expert seconds per episode")
    p.add_argument("--refine-iters", type=int, default=D.refine_iters, help="LNS iterations after LaCAM (0 = none)")
    p.add_argument("--expert-seed", type=int, default=D.expert_seed)
    p.add_argument("--pad-to", type=int, default=D.pad_to)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_data)
    return p


def cmd_recovery(args) -> int:
    import dataclasses

    from steam_jax._io import check_writable
    from steam_jax.train.primal2_data import Primal2DataConfig, read_manifest
    from steam_jax.train.primal2_recovery import RecoveryConfig, generate_recovery_dataset

    try:
        check_writable(args.out, directory=True)
        base = Primal2DataConfig.from_dict(read_manifest(args.base)["config"])
        data = dataclasses.replace(base, map_seed_offset=args.map_seed_offset,
                                   episodes_per_shard=args.episodes_per_shard)
        rcfg = RecoveryConfig(data=data, max_steps=args.max_steps, window=args.window, min_gain=args.min_gain,
                              dtype=args.dtype, chunk=args.chunk, anchor=args.anchor)
        m = generate_recovery_dataset(args.out, args.checkpoint, args.base, rcfg, shards=args.shards,
                                      weight=args.weight, progress=not args.quiet)
    except ValueError as e:
        print(f"steam-jax: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: m[k] for k in ("num_samples", "num_recovery_samples", "num_episodes")}
                     | {"shards": len(m["shards"])}))
    return 0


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


def _train_config(args):
    from steam_jax.train.primal2_trainer import Primal2TrainConfig

    return Primal2TrainConfig(
        lanes=args.lanes, chunk_len=args.chunk_len, replay_on_target=args.replay_on_target, optimizer=args.optimizer, lr=args.lr,
        warmup_steps=args.warmup_steps, lr_decay=args.lr_decay, grad_clip=args.grad_clip, max_steps=args.max_steps,
        dtype=args.dtype, data_seed=args.data_seed, param_seed=args.param_seed, val_every_s=args.val_every_s,
        val_episodes=args.val_episodes, val_agents=args.val_agents, val_world=args.val_world,
        val_max_steps=args.val_max_steps, val_on_target=args.val_on_target, ckpt_every_s=args.ckpt_every_s)


def cmd_train(args) -> int:
    from steam_jax._io import check_writable
    from steam_jax.train.primal2_trainer import train

    try:
        check_writable(args.out, directory=True)  # in seconds, before any data is loaded or compiled
        cfg = _train_config(args)
        out = train(cfg, args.data, args.out, val_dir=args.val, resume=args.resume, resume_from=args.resume_from,
                    init_from=args.init_from,
                    allow_changes=tuple(args.allow_change or ()), stop_step=args.stop_step,
                    time_budget_s=args.time_budget, progress=not args.quiet)
    except ValueError as e:  # includes CheckpointMismatchError
        print(f"steam-jax: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(out))
    return 0


def add_train_parser(subparsers) -> argparse.ArgumentParser:
    from steam_jax.train.primal2_trainer import Primal2TrainConfig as C

    p = subparsers.add_parser("train-primal2", help="train PRIMAL2 by imitation (truncated BPTT over per-agent "
                              "sequences; checkpoints every --ckpt-every-s; --resume continues exactly)")
    p.add_argument("--data", required=True, help="a data-primal2 dataset directory")
    p.add_argument("--val", default=None, help="held-out data-primal2 dataset (teacher-forced loss)")
    p.add_argument("--out", required=True, help="run directory (train_state.msgpack, policy.msgpack, log.jsonl, curve.png)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/train_state.msgpack (same hyper-parameters)")
    p.add_argument("--resume-from", default=None, help="continue from this train_state.msgpack; writes to OUT")
    p.add_argument("--init-from", default=None,
                   help="start a new run from this PRIMAL2 policy.msgpack (warm start: its params, a fresh optimiser)")
    p.add_argument("--allow-change", action="append",
                   choices=["max_steps", "lr", "lr_decay", "warmup_steps", "grad_clip", "dtype", "beta1", "beta2", "eps"],
                   help="on resume, let this field differ from the checkpoint (the run is then no longer the original trajectory)")
    p.add_argument("--lanes", type=_lanes, default=C.lanes,
                   help="agents x lanes per group, e.g. 8x2,16x1,32x1,64x1 (the default)")
    p.add_argument("--chunk-len", type=int, default=C.chunk_len, help="truncated-BPTT chunk length T")
    p.add_argument("--replay-on-target", choices=["finish", "nothing"], default=C.replay_on_target,
                   help="replay the plans with arrived agents leaving the map (finish) or staying on their goals")
    p.add_argument("--optimizer", choices=["nadam", "adam"], default=C.optimizer)
    p.add_argument("--lr", type=float, default=C.lr)
    p.add_argument("--warmup-steps", type=int, default=C.warmup_steps)
    p.add_argument("--lr-decay", type=float, default=C.lr_decay, help="lr / sqrt(1 + decay * step)")
    p.add_argument("--grad-clip", type=float, default=C.grad_clip)
    p.add_argument("--max-steps", type=int, default=C.max_steps)
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default=C.dtype)
    p.add_argument("--data-seed", type=int, default=C.data_seed)
    p.add_argument("--param-seed", type=int, default=C.param_seed)
    p.add_argument("--val-every-s", type=float, default=C.val_every_s, help="closed-loop validation period (<= 0: off)")
    p.add_argument("--val-episodes", type=int, default=C.val_episodes)
    p.add_argument("--val-agents", type=int, default=C.val_agents)
    p.add_argument("--val-world", type=int, default=C.val_world)
    p.add_argument("--val-max-steps", type=int, default=C.val_max_steps)
    p.add_argument("--val-on-target", choices=["nothing", "finish"], default=C.val_on_target)
    p.add_argument("--ckpt-every-s", type=float, default=C.ckpt_every_s)
    p.add_argument("--stop-step", type=int, default=None, help="stop after this step (schedule unchanged)")
    p.add_argument("--time-budget", type=float, default=None, help="stop (and checkpoint) after this many seconds")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_train)
    return p
