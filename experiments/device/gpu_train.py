"""One prepared GPU run: imitation data on the CPU cores, a MAPF-GPT-2M run on the GPU,
then the target cells of the benchmark. Sized for ~10 minutes of an H100 (16 cores); ``--tiny`` runs the
same code path at toy size on a CPU (tests/experiments/test_gpu_train_script.py).

Stages (each one resumable: rerunning the command continues where it stopped):

1. **validation data** (``--val-budget`` samples, map seeds 1,000,000..., all workers);
2. **training data** in a background process (``steam-jax data``, ``--workers - 1`` processes, map seeds
   128...) that keeps generating while the model trains; training starts once ``--min-samples`` are
   there and picks up new shards at every epoch boundary (``trainer._Stream``);
3. **training** (``steam_jax.train.train``) for ``--train-minutes`` or ``--max-iters`` steps, whichever
   comes first (the cosine schedule is sized by ``--max-iters``: set it from a measured s/step, which
   ``summary.json`` reports); the data process is stopped afterwards;
4. **export** of the policy to the official PyTorch format (``OUT/mapf-gpt-2M-steam-jax.pt``);
5. **evaluation grid**: the target cells (random-16/32, mazes-16/32, warehouse-64), model alone,
   sampled actions, ``--eval-episodes`` per cell (first E benchmark maps with task seed 0; warehouse
   seeds 0..E-1), one JSON entry per finished cell in ``OUT/eval.json``.

Benchmark tasks need pogema (``pogema_bridge``), which the device image lacks. So make them here first,
into an ignored folder that the device call carries (the bundle holds the benchmark's maps: never
commit it)::

    echo /.device_tasks/ >> .git/info/exclude
    python experiments/device/gpu_train.py --make-task-bundle .device_tasks/cells.npz --eval-episodes 32

and pass ``--task-bundle .device_tasks/cells.npz`` there: the grid then runs on exactly the benchmark's
tasks. Without pogema and without a bundle, ``--eval-source heldout`` evaluates on generated held-out maps
(seeds 3,000,000...) instead, and ``auto`` (default) picks that fallback by itself and says so in
``summary.json``. A bundle that does not hold every cell's episodes is refused before any data or training.

On the accelerator machine (with ``.device_tasks`` copied along)::

    PYTHONUNBUFFERED=1 python experiments/device/gpu_train.py --out $OUT/run --train-minutes 5.5 \
        --data-budget 3000000 --max-iters 2000 --task-bundle .device_tasks/cells.npz 2>&1 | tee $OUT/log.txt
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "experiments" / "device"))
sys.path.insert(0, str(REPO / "experiments" / "eval"))  # model_card_eval: the benchmark cells

from _gpu_run import data_beside, num_samples  # noqa: E402

CELLS = [("random", 16), ("random", 32), ("mazes", 16), ("mazes", 32), ("warehouse", 64)]
TINY_CELLS = [("random", 4), ("mazes", 4)]


def _args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="run folder (required unless --make-task-bundle)")
    ap.add_argument("--tiny", action="store_true", help="toy sizes for a CPU smoke test")
    ap.add_argument("--workers", type=int, default=16, help="CPU processes for the data")
    ap.add_argument("--data-budget", type=int, default=3_000_000, help="training samples to generate at most")
    ap.add_argument("--val-budget", type=int, default=16_384)
    ap.add_argument("--min-samples", type=int, default=200_000, help="training starts once this many exist")
    ap.add_argument("--train-minutes", type=float, default=5.5)
    ap.add_argument("--model", default="2M", choices=["2M", "6M"])
    ap.add_argument("--batch-size", type=int, default=4096)
    ap.add_argument("--micro-batch", type=int, default=4096)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--warmup-iters", type=int, default=100)
    ap.add_argument("--max-iters", type=int, default=2000)
    ap.add_argument("--eval-episodes", type=int, default=32)
    ap.add_argument("--eval-source", default="auto", choices=["auto", "benchmark", "heldout"])
    ap.add_argument("--task-bundle", help="the benchmark cells' tasks, made here with --make-task-bundle: the "
                    "device image has no pogema, and with this file the grid still runs on the benchmark's tasks")
    ap.add_argument("--make-task-bundle", metavar="FILE",
                    help="write the eval cells' tasks (needs pogema) to FILE and exit; keep FILE in an ignored folder")
    a = ap.parse_args(argv)
    if not a.out and not a.make_task_bundle:
        ap.error("--out is required")
    if a.tiny:
        a.workers, a.data_budget, a.val_budget, a.min_samples = 2, 150, 40, 150
        a.batch_size, a.micro_batch, a.lr, a.warmup_iters, a.max_iters = 16, 16, 1e-3, 1, 3
        a.eval_episodes, a.train_minutes = 1, 5.0
    if a.workers < 2:
        ap.error("--workers must be >= 2 (one data process runs beside the trainer)")
    return a


def _data_config(a, val: bool):
    from steam_jax.train.data import DataConfig

    kw = dict(maps_per_shard=1, agents=(4,), time_limit=2.0) if a.tiny else dict(maps_per_shard=2 if val else 4)
    return DataConfig(map_seed_offset=1_000_000 if val else 128, **kw)


def _data_cmd(a, cfg, out):
    return ["data", "--out", str(out), "--budget", str(a.data_budget),
            "--workers", str(a.workers - 1), "--maps-per-shard", str(cfg.maps_per_shard),
            "--agents", *map(str, cfg.agents), "--map-seed-offset", str(cfg.map_seed_offset),
            "--time-limit", str(cfg.time_limit), "--quiet"]


def _train_config(a):
    from steam_jax.policies.mapf_gpt.model import CONFIGS
    from steam_jax.train.trainer import TrainConfig

    if a.tiny:
        size = dict(n_layer=1, n_head=2, n_embd=16)
    else:
        c = CONFIGS[a.model]
        size = dict(n_layer=c.n_layer, n_head=c.n_head, n_embd=c.n_embd)
    return TrainConfig(**size, batch_size=a.batch_size, micro_batch=a.micro_batch, lr=a.lr, warmup_iters=a.warmup_iters,
                       max_iters=a.max_iters, dtype="float32" if a.tiny else "bfloat16", eval_every=0 if a.tiny else 200,
                       eval_samples=a.val_budget, eval_batch=min(1024, a.val_budget), ckpt_every_s=60.0,
                       log_every=1 if a.tiny else 10)


def _env_config(a):
    from steam_jax.env import EnvConfig

    return EnvConfig(collision_system="soft", on_target="nothing", max_episode_steps=32 if a.tiny else 128)


def _cell_specs(a, set_name, n):
    """The benchmark episodes of one cell, as the model card picks them (``model_card_eval.cell_specs``)."""
    from model_card_eval import cell_specs

    return cell_specs(set_name, n, a.eval_episodes)


def _cells(a):
    """The evaluation cells of this run: the toy grid under --tiny, else the target cells."""
    return TINY_CELLS if a.tiny else CELLS


def _bundle_tasks(a):
    """{cell: tasks} from --task-bundle, read (and checked against every cell) before any compute."""
    from steam_jax import evaluation

    return {f"{s}-{n}": evaluation.load_task_bundle(a.task_bundle, _cell_specs(a, s, n), _env_config(a))
            for s, n in _cells(a)}


def _eval_grid(a, policy_path, out_json, source: str, bundle=None) -> dict:
    from steam_jax import evaluation
    from steam_jax.policies.mapf_gpt import load_checkpoint, make_mapf_gpt_policy

    from steam_jax._io import atomic_write_json

    cfg, params = load_checkpoint(policy_path)
    policy = make_mapf_gpt_policy(cfg, params)
    env_cfg = _env_config(a)
    done = json.loads(Path(out_json).read_text()) if Path(out_json).is_file() else {}
    if done and done.get("_setting") != {"policy": str(policy_path), "episodes": a.eval_episodes, "source": source}:
        done = {}  # another checkpoint or size: start the grid again
    done["_setting"] = {"policy": str(policy_path), "episodes": a.eval_episodes, "source": source}
    for set_name, n in _cells(a):
        key = f"{set_name}-{n}"
        if key in done:
            continue
        t0 = time.time()
        if source == "benchmark":  # the tasks from pogema, or from the bundle made where pogema is
            recs = evaluation.evaluate_policy(env_cfg, policy, policy.params, _cell_specs(a, set_name, n), algorithm="model",
                                              seed=0, chunk_size=64, action_mode="sample", progress=False,
                                              tasks=None if bundle is None else bundle[key])
            csr = [r["metrics"]["CSR"] for r in recs]
            isr = [r["metrics"]["ISR"] for r in recs]
        else:  # generated held-out maps of the same kind (no pogema needed); warehouse has no generator here
            if set_name == "warehouse":
                continue
            csr, isr = _heldout_cell(a, env_cfg, policy, set_name, n)
        done[key] = {"episodes": len(csr), "CSR": list(evaluation.mean_ci(csr)), "ISR": list(evaluation.mean_ci(isr)),
                     "seconds": round(time.time() - t0, 1)}
        atomic_write_json(out_json, done)
        print(f"eval {key}: CSR {done[key]['CSR'][0]:.3f}±{done[key]['CSR'][1]:.3f} ({len(csr)} episodes)", flush=True)
    return done


def _heldout_cell(a, env_cfg, policy, set_name, n):
    import jax

    from steam_jax.train import ddg

    cfg = ddg.DDGConfig(maze_fraction=1.0 if set_name == "mazes" else 0.0, eval_map_seed_offset=3_000_000,
                        agents=(n,), eval_agents=(n,), eval_episodes=a.eval_episodes)
    inst = ddg.map_instances(cfg, cfg.eval_map_seed_offset, [(j, n) for j in range(a.eval_episodes)])
    keys = [jax.random.fold_in(jax.random.PRNGKey(0), k) for k in range(len(inst))]
    fn = ddg.policy_rollout_fn(env_cfg, policy, "sample", 1.0, False)
    out = ddg.run_episodes(fn, policy.params, ddg.make_tasks(inst), keys, chunk=64, shape=(cfg.pad_to, cfg.pad_to))
    return out["CSR"].tolist(), out["ISR"].tolist()


def main(argv=None) -> int:
    a = _args(argv)
    from steam_jax._io import atomic_write_json
    from steam_jax.train import trainer
    from steam_jax.train.data import generate_dataset

    if a.make_task_bundle:
        from steam_jax import evaluation

        specs = [sp for s, n in _cells(a) for sp in _cell_specs(a, s, n)]
        path = evaluation.save_task_bundle(a.make_task_bundle, specs, _env_config(a))
        print(f"wrote {len(specs)} tasks to {path} ({path.stat().st_size} bytes)")
        return 0
    bundle = _bundle_tasks(a) if a.task_bundle else None  # a wrong bundle fails here, before any data or training
    source = a.eval_source  # settled now, so a benchmark grid that cannot run stops before any data or training
    if source != "heldout" and bundle is None:
        try:
            import pogema  # noqa: F401

            source = "benchmark"
        except ImportError:
            if source == "benchmark":
                raise SystemExit("--eval-source benchmark needs pogema or --task-bundle (made with --make-task-bundle "
                                 "where pogema is installed)") from None
            source = "heldout"
    elif source == "auto":
        source = "benchmark"  # the bundle holds the benchmark's tasks
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.time()
    timings = {}
    train_dir, val_dir, run_dir = out / "data_train", out / "data_val", out / "train"

    t0 = time.time()
    generate_dataset(val_dir, _data_config(a, True), budget=a.val_budget, workers=a.workers, progress=False)
    timings["val_data_s"] = round(time.time() - t0, 1)

    t0 = time.time()
    with data_beside(_data_cmd(a, _data_config(a, False), train_dir), train_dir, out / "data_train.log",
                     min_samples=a.min_samples, at_least=min(a.min_samples, a.batch_size)):
        timings["data_wait_s"] = round(time.time() - t0, 1)
        cfg = _train_config(a)
        t0 = time.time()
        resume = (run_dir / trainer.STATE_FILE).is_file()
        summary = trainer.train(cfg, train_dir, run_dir, val_dir=val_dir, resume=resume,
                                time_budget_s=a.train_minutes * 60, progress=True, plot=True)
        timings["train_s"] = round(time.time() - t0, 1)
    rows = [json.loads(x) for x in (run_dir / "log.jsonl").read_text().splitlines() if x.strip()]
    step_s = [r["step_s"] for r in rows if r.get("kind") == "train"][1:]  # the first row includes compilation
    policy = run_dir / trainer.POLICY_FILE
    exported = None
    try:
        from steam_jax.policies.mapf_gpt.export import export_torch_checkpoint

        exported = str(export_torch_checkpoint(policy, out / f"mapf-gpt-{'tiny' if a.tiny else a.model}-steam-jax.pt")[1])
    except ImportError as e:  # no torch: the msgpack policy is still there
        exported = f"not exported: {e}"
    t0 = time.time()
    grid = _eval_grid(a, policy, out / "eval.json", source, bundle)
    timings["eval_s"] = round(time.time() - t0, 1)
    timings["total_s"] = round(time.time() - t_all, 1)
    import jax

    result = {"device": str(jax.devices()[0]), "train_samples_available": num_samples(train_dir),
              "val_samples": num_samples(val_dir), "train": summary, "train_config": cfg.to_dict(),
              "s_per_step_median": float(sorted(step_s)[len(step_s) // 2]) if step_s else None,
              "policy": str(policy), "exported": exported, "eval_source": source,
              "eval": {k: v for k, v in grid.items() if not k.startswith("_")}, "timings": timings}
    atomic_write_json(out / "summary.json", result)
    from steam_jax import report

    print(report.markdown_table(["cell", "episodes", "CSR", "ISR"],
                                ([k, v["episodes"], report.format_value("CSR", v["CSR"]), report.format_value("ISR", v["ISR"])]
                                 for k, v in result["eval"].items())))
    print(json.dumps({k: result[k] for k in ("device", "train_samples_available", "s_per_step_median", "timings")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
