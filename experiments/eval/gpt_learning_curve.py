"""Closed-loop learning curve of MAPF-GPT checkpoints on held-out maps.

Every checkpoint plays the *same* held-out episodes with the same keys as the DDG fine-tuning
rounds (``steam_jax.train.ddg.evaluate_held_out``: maps from seed 3,000,000 on, never in any training set nor
the benchmark; 16 maps x {16, 32} agents, 90 % mazes, sampled actions at T=1, 128 steps, soft
collisions), so rows pair with each other and with the DDG curve (``RUN/curve.jsonl``). The
benchmark maps are not used: this curve is what a checkpoint is *chosen* on, and the benchmark is
what it is then reported on.

    python experiments/eval/gpt_learning_curve.py --out experiments/results/gpt_learning_curve.json \
        --checkpoint 'shipped=checkpoints/mapf-gpt-2l64-cpu.msgpack' \
        --checkpoint 'p3-06000=runs/gpt2l64-p3/snapshots/step_06000.msgpack' ...

``--checkpoint NAME=PATH[@SAMPLES]``: SAMPLES (training samples seen) is taken from the name's
trailing step (``...-STEP``, x batch 64) when not given, else left unknown. Each finished checkpoint is
written at once (atomically) and skipped when the script is rerun with the same file (sha256); a
file made with another held-out config is refused. A checkpoint's finished chunks wait in
``OUT.<sha256[:16]>.partial`` until its row is written, so a run killed mid-evaluation (a 2M model
takes an hour here) resumes from its last chunk with the same result. Prints the curve and each row's paired difference
against ``--reference`` (default: the first checkpoint).
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from steam_jax import report, resumable
from steam_jax._io import atomic_write_json
from steam_jax.evaluation import paired_differences
from steam_jax.policies.mapf_gpt.checkpoint import load_checkpoint
from steam_jax.train.ddg import DDGConfig, evaluate_held_out

FORMAT = "steam_jax.gpt_learning_curve"
# The held-out set of the DDG run in experiments/studies/ddg.md (its --eval-episodes 16).
HELD_OUT = DDGConfig(eval_episodes=16)
EVAL_FIELDS = ("eval_episodes", "eval_agents", "eval_map_seed_offset", "eval_seed", "maze_fraction",
               "max_episode_steps", "action_mode", "temperature", "pad_to")


def parse_checkpoint(text: str, batch: int = 64) -> tuple[str, Path, int | None]:
    if "=" not in text:
        raise ValueError(f"--checkpoint {text!r}: expected NAME=PATH[@SAMPLES]")
    name, rest = text.split("=", 1)
    samples = None
    if "@" in rest:
        rest, s = rest.rsplit("@", 1)
        samples = int(s)
    path = Path(rest)
    if not path.is_file():
        raise FileNotFoundError(f"--checkpoint {name}: no file {path}")
    if samples is None:
        m = re.search(r"(\d+)$", name)
        samples = int(m.group(1)) * batch if m else None
    return name, path, samples


def held_out_fields(cfg: DDGConfig) -> dict:
    d = cfg.to_dict()
    return {k: d[k] for k in EVAL_FIELDS}


def paired(a: list[dict], b: list[dict], key: str):
    """``a - b`` of ``key`` over the held-out episodes both played, paired by (map, agents) with
    ``evaluation.paired_differences`` -> ((mean, 95% CI), pairs)."""
    wrap = lambda eps: [{"env_grid_search": e, "metrics": e} for e in eps]  # noqa: E731
    d = paired_differences(wrap(a), wrap(b), (key,), match=("map", "agents"))
    return (d[key], d["n"]) if d else ((float("nan"), float("nan")), 0)


def read_existing(out: Path, doc: dict) -> dict | None:
    """The document already at ``out`` (None if there is none); refused if it was made with another
    held-out config or dtype than ``doc``, whose rows it must not be mixed with."""
    if not out.exists():
        return None
    old = json.loads(out.read_text())
    if old.get("format") != FORMAT or old.get("held_out") != doc["held_out"] or old.get("dtype") != doc["dtype"]:
        raise ValueError(f"{out} was made with another held-out config or dtype; use another --out")
    return old


def partial_run(out: Path, doc: dict, digest: str) -> resumable.PartialRun:
    """The finished chunks of one checkpoint's evaluation (``OUT.<sha256[:16]>.partial``: one file per
    checkpoint, so two processes evaluating into one ``out`` never write the same file). One of
    another held-out config, dtype or checkpoint is refused (``ValueError``)."""
    config = {"held_out": doc["held_out"], "dtype": doc["dtype"], "sha256": digest}
    return resumable.PartialRun.open(f"{out}.{digest[:16]}", config, resume=True)


def add_row(out: Path, doc: dict, name: str, row: dict) -> dict:
    """Write ``doc`` with ``row`` under ``name``, keeping rows another process wrote to ``out`` since
    ``doc`` was read (two size-study arms can finish their evaluations into one file). Returns the
    merged document."""
    fresh = read_existing(out, doc)
    if fresh is not None:
        doc = {**doc, "rows": {**doc["rows"], **fresh["rows"]}}
    doc = {**doc, "rows": {**doc["rows"], name: row}}
    atomic_write_json(out, doc)
    return doc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", action="append", required=True, help="NAME=PATH[@SAMPLES]; repeat")
    ap.add_argument("--out", required=True)
    ap.add_argument("--reference", default=None, help="checkpoint NAME the paired column subtracts")
    ap.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float32"))
    ap.add_argument("--time-budget", type=float, default=None, help="seconds; no new checkpoint after that")
    ap.add_argument("--plot", default=None, help="also plot held-out CSR / ISR against samples to this PNG")
    args = ap.parse_args(argv)

    ckpts = [parse_checkpoint(c) for c in args.checkpoint]  # every file checked before any compute
    names = [c[0] for c in ckpts]
    if len(set(names)) != len(names):
        raise ValueError(f"--checkpoint names repeat: {names}")
    ref = args.reference or names[0]
    if ref not in names:
        raise ValueError(f"--reference {ref!r} is not one of {names}")
    out = Path(args.out)
    doc = {"format": FORMAT, "held_out": held_out_fields(HELD_OUT), "dtype": args.dtype, "rows": {}}
    doc = read_existing(out, doc) or doc
    t0 = time.time()
    for name, path, samples in ckpts:
        digest = resumable.file_digest(path)
        row = doc["rows"].get(name)
        if row is not None and row["sha256"] == digest:
            continue
        if args.time_budget is not None and time.time() - t0 > args.time_budget:
            print(f"time budget reached before {name}")
            break
        cfg, params = load_checkpoint(path)
        t = time.time()
        part = partial_run(out, doc, digest)  # after every chunk, so a killed run loses one chunk at most
        finished = {k: v for (_, k), v in part.done(name).items()}
        if finished:
            print(f"{name}: resuming after {len(finished)} finished episodes", flush=True)
        res = evaluate_held_out(HELD_OUT, cfg, jax.tree_util.tree_map(jnp.asarray, params), dtype=args.dtype,
                                done=finished, on_chunk=lambda new, part=part, name=name: part.add(
                                    name, {(0, k): v for k, v in new.items()}))
        res.update(sha256=digest, path=str(path), samples=samples, eval_wall_s=round(time.time() - t, 1),
                   date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
        doc = add_row(out, doc, name, res)
        part.drop(name)
        print(f"{name}: CSR {res['CSR'][0]:.3f}±{res['CSR'][1]:.3f} ISR {res['ISR'][0]:.3f}±{res['ISR'][1]:.3f} "
              f"({res['eval_wall_s']} s)", flush=True)
    done = [n for n in names if n in doc["rows"]]
    print(render(doc, done, ref))
    if args.plot:
        plot(doc, done, args.plot)
    return 0


def plot(doc: dict, names: list[str], path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted((doc["rows"][n] for n in names if doc["rows"][n].get("samples")), key=lambda r: r["samples"])
    x = [r["samples"] for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    for a, key in zip(ax, ("CSR", "ISR")):
        for sub, style in (("16", "o-"), ("32", "s--")):
            a.plot(x, [r["by_agents"][sub][key][0] for r in rows], style, label=f"{sub} agents")
        a.errorbar(x, [r[key][0] for r in rows], yerr=[r[key][1] for r in rows], fmt="k.-", capsize=3, label="all (95% CI)")
        a.set_xscale("log")
        a.set_xlabel("training samples seen")
        a.set_ylabel(f"held-out {key}")
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    fig.suptitle("MAPF-GPT closed loop on held-out maps (sampled, 128 steps)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def render(doc: dict, names: list[str], ref: str) -> str:
    rows = doc["rows"]
    agents = sorted({a for n in names for a in rows[n]["by_agents"]}, key=int)  # 16 and 32 for HELD_OUT
    head = ["checkpoint", "samples", "CSR", "ISR", *(f"{a} agents CSR / ISR" for a in agents), f"CSR − {ref}", f"ISR − {ref}"]
    body = []
    for n in names:
        r = rows[n]
        by = r["by_agents"]
        cells = [f"{by[a]['CSR'][0]:.3f} / {by[a]['ISR'][0]:.3f}" if a in by else report.MISSING for a in agents]
        if n == ref or ref not in rows:
            d = ["-", "-"]
        else:
            d = []
            for k in ("CSR", "ISR"):
                (m, ci), _ = paired(r["per_episode"], rows[ref]["per_episode"], k)
                d.append(report.format_diff((m, ci)))
        s = f"{r['samples']:,}" if r.get("samples") else "?"
        body.append([n, s, report.format_mean_ci(r["CSR"]), report.format_mean_ci(r["ISR"]), *cells, *d])
    return report.markdown_table(head, body)


if __name__ == "__main__":
    raise SystemExit(main())
