"""One prepared GPU run for PRIMAL2. Expert data is generated on the CPU cores while a
warm-started PRIMAL2 run trains on the GPU. Then come the target cells: dense 40x40 PRIMAL2 mazes
with 32 and 64 agents, alone and +STEAM.

Sized for ~10 minutes of an H100 with 16 cores. ``--tiny`` runs the same code path at toy size on a
CPU (tests/experiments/test_gpu_train_primal2_script.py).

Stages. Rerunning the command continues where it stopped.

1. **Validation data.** ``--val-budget`` agent-steps of ``data-primal2`` with map-seed offset 1, the
   same config as the CPU run's validation set (``data/primal2-val``), made with all workers.
2. **Training data**, in a background process: ``steam-jax data-primal2`` with ``--workers - 1``
   processes and the default config, the one the CPU dataset was made with.
   - ``--init-data DIR`` first copies an existing dataset of that config (the CPU run's 2.0M
     agent-steps) into ``OUT/data_train``. The generator then continues its episode sequence.
   - The trainer picks up new shards at each lane group's next epoch boundary.
3. **Training** (``primal2_trainer.train``) for ``--train-minutes``.
   - By default it warm-starts from ``--init-from`` (``checkpoints/primal2-cpu.msgpack``): the CPU
     run's params, with a fresh optimiser and the GPU's larger ``--lanes``.
   - ``--init-from none`` trains from scratch.
   - A run directory that already holds a train state is resumed instead.
4. **Evaluation.** ``experiments/paper/primal2_protocol.py`` runs the trained policy on the dense
   mazes with 32 and 64 agents (``--eval-agents``), ``--eval-episodes`` per cell, alone and +STEAM,
   with the same episodes and keys. Cells land in ``OUT/eval.json`` as they finish.
5. **Summary.** ``OUT/summary.json`` holds the device, samples, s/step, timings and the cells' CSR /
   ISR.

On the accelerator machine, with the CPU datasets copied into the git-ignored ``data/`` of the work
tree (``data/primal2-train``, ``data/primal2-val``)::

    PYTHONUNBUFFERED=1 python experiments/device/gpu_train_primal2.py --out $OUT/run --train-minutes 6 \
        --init-data data/primal2-train 2>&1 | tee $OUT/log.txt
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "experiments" / "device"))

from _gpu_run import data_beside, median_step_s, num_samples, run_dirs, timed, write_summary  # noqa: E402

DEFAULT_INIT = REPO / "checkpoints" / "primal2-cpu.msgpack"
# GPU lanes: 4 groups, 1,024 agent sequences x 16 steps = 16k samples per optimiser step (CPU: 1k).
GPU_LANES = "8x16,16x8,32x8,64x8"
TINY_DATA = dict(episodes_per_shard=2, world_min=10, world_max=10, density_min=0.2, density_max=0.5, walls_min=2,
                 walls_max=4, warehouse_fraction=0.0, agents=(4,), max_agent_fraction=0.3, refine_iters=5,
                 time_limit=10.0, pad_to=11)


def _args(argv=None):
    from steam_jax.train.cli import parse_lanes as _lanes

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--tiny", action="store_true", help="toy sizes for a CPU smoke test")
    ap.add_argument("--workers", type=int, default=16, help="CPU processes for the data")
    ap.add_argument("--data-budget", type=int, default=6_000_000, help="training agent-steps to hold at most")
    ap.add_argument("--val-budget", type=int, default=30_000)
    ap.add_argument("--init-data", default=None, help="copy this data-primal2 dataset (default config) first")
    ap.add_argument("--init-from", default=str(DEFAULT_INIT),
                    help="PRIMAL2 policy.msgpack to warm-start from ('none': from scratch)")
    ap.add_argument("--min-samples", type=int, default=200_000, help="training starts once this many exist")
    ap.add_argument("--train-minutes", type=float, default=6.0)
    ap.add_argument("--lanes", type=_lanes, default=_lanes(GPU_LANES))
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--max-steps", type=int, default=100_000)
    ap.add_argument("--val-every-s", type=float, default=120.0, help="closed-loop validation period")
    ap.add_argument("--eval-episodes", type=int, default=32)
    ap.add_argument("--eval-agents", default="32,64")
    a = ap.parse_args(argv)
    if a.tiny:
        a.workers, a.data_budget, a.val_budget, a.min_samples = 2, 150, 30, 100
        a.lanes, a.max_steps, a.train_minutes, a.val_every_s = ((4, 1),), 2, 5.0, 0.0
        a.eval_episodes, a.eval_agents = 1, "4"
    if a.workers < 2:
        ap.error("--workers must be >= 2 (one data process runs beside the trainer)")
    if a.init_data is not None and not (Path(a.init_data) / "manifest.json").is_file():
        ap.error(f"--init-data {a.init_data}: no data-primal2 manifest.json there")
    a.init_from = None if a.init_from.lower() == "none" else a.init_from
    if a.init_from is not None and not Path(a.init_from).is_file():
        ap.error(f"--init-from {a.init_from}: no such file (give 'none' to train from scratch)")
    try:
        a.eval_agents_list = [int(x) for x in a.eval_agents.split(",")]
    except ValueError:
        ap.error(f"--eval-agents expects comma-separated integers, got {a.eval_agents!r}")
    return a


def _data_config(a, val: bool):
    from steam_jax.train.primal2_data import Primal2DataConfig

    return Primal2DataConfig(**(TINY_DATA if a.tiny else {}), map_seed_offset=1 if val else 0)


def _data_cmd(a, cfg, out):
    return ["data-primal2", "--out", str(out), "--budget", str(a.data_budget),
            "--workers", str(a.workers - 1), "--episodes-per-shard", str(cfg.episodes_per_shard),
            "--world-min", str(cfg.world_min), "--world-max", str(cfg.world_max),
            "--density-min", str(cfg.density_min), "--density-max", str(cfg.density_max),
            "--walls-min", str(cfg.walls_min), "--walls-max", str(cfg.walls_max),
            "--warehouse-fraction", str(cfg.warehouse_fraction), "--agents", *map(str, cfg.agents),
            "--max-agent-fraction", str(cfg.max_agent_fraction), "--map-seed-offset", str(cfg.map_seed_offset),
            "--time-limit", str(cfg.time_limit), "--refine-iters", str(cfg.refine_iters),
            "--expert-seed", str(cfg.expert_seed), "--pad-to", str(cfg.pad_to), "--quiet"]


def _train_config(a):
    from steam_jax.train.primal2_trainer import Primal2TrainConfig

    if a.tiny:
        return Primal2TrainConfig(lanes=a.lanes, chunk_len=4, lr=1e-3, warmup_steps=1, max_steps=a.max_steps,
                                  val_every_s=0.0, ckpt_every_s=60.0)
    return Primal2TrainConfig(lanes=a.lanes, lr=a.lr, max_steps=a.max_steps, dtype="bfloat16",
                              val_every_s=a.val_every_s, val_episodes=32, val_agents=32, ckpt_every_s=60.0)


def _seed_data(a, train_dir: Path) -> str | None:
    """Copy --init-data into an empty OUT/data_train (once); the generator then continues it."""
    if a.init_data is None or (train_dir / "manifest.json").is_file():
        return None
    from steam_jax.train.primal2_data import Primal2DataConfig, read_manifest

    have = Primal2DataConfig.from_dict(read_manifest(a.init_data)["config"])
    if have != _data_config(a, False):
        raise SystemExit(f"--init-data {a.init_data} was made with another config than this script's: {have}")
    tmp = train_dir.with_name(train_dir.name + ".copying")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(a.init_data, tmp)
    tmp.rename(train_dir)  # complete or absent
    return str(a.init_data)


def main(argv=None) -> int:
    a = _args(argv)
    from steam_jax.train import primal2_trainer as tr
    from steam_jax.train.primal2_data import generate_dataset

    out, train_dir, val_dir, run_dir = run_dirs(a.out)
    t_all = time.time()
    timings = {}
    with timed(timings, "val_data_s"):
        generate_dataset(val_dir, _data_config(a, True), budget=a.val_budget, workers=a.workers, progress=False)
        seeded = _seed_data(a, train_dir)

    with data_beside(_data_cmd(a, _data_config(a, False), train_dir), train_dir, out / "data_train.log",
                     min_samples=a.min_samples, timings=timings):
        cfg = _train_config(a)
        with timed(timings, "train_s"):
            resume = (run_dir / tr.STATE_FILE).is_file()
            summary = tr.train(cfg, train_dir, run_dir, val_dir=val_dir, resume=resume,
                               init_from=None if resume else a.init_from, time_budget_s=a.train_minutes * 60,
                               progress=True, plot=True)
    policy = run_dir / tr.POLICY_FILE

    with timed(timings, "eval_s"):
        sys.path.insert(0, str(REPO / "experiments" / "paper"))
        import primal2_protocol

        eval_json = out / "eval.json"
        if eval_json.is_file():  # cells of another policy (training went on after them): keep them aside
            from steam_jax.resumable import file_digest

            # primal2_protocol records the checkpoint in each cell's plan (and refuses a file of another one)
            stored = {a["checkpoint"]["sha256"] for c in json.loads(eval_json.read_text())["cells"]
                      for a in c["plan"]["arms"] if a.get("checkpoint")}
            if stored != {file_digest(policy)}:
                eval_json.replace(out / f"eval.{int(time.time())}.json")
        primal2_protocol.main(["--checkpoint", str(policy), "--sets", "dense_mazes", "--agents", a.eval_agents,
                               "--episodes", str(a.eval_episodes), "--shield-cells", "none", "--out", str(eval_json),
                               "--chunk-size", str(a.eval_episodes), *(["--max-steps", "16"] if a.tiny else [])])
    timings["total_s"] = round(time.time() - t_all, 1)
    from steam_jax import evaluation

    cells = {}
    for c in json.loads(eval_json.read_text())["cells"]:
        recs = c["records"]
        cells[f"dense_mazes-{c['num_agents']} {c['algorithm']}"] = {
            "episodes": len(recs), "CSR": list(evaluation.mean_ci([r["metrics"]["CSR"] for r in recs])),
            "ISR": list(evaluation.mean_ci([r["metrics"]["ISR"] for r in recs])), "wall_s": c["wall_s"]}
    import jax

    return write_summary(out, {
        "device": str(jax.devices()[0]), "train_samples_available": num_samples(train_dir),
        "val_samples": num_samples(val_dir), "init_data": seeded, "init_from": a.init_from, "resumed": resume,
        "train": summary, "train_config": cfg.to_dict(), "s_per_step_median": median_step_s(run_dir / tr.LOG_FILE),
        "policy": str(policy), "eval": cells, "timings": timings})


if __name__ == "__main__":
    sys.exit(main())
