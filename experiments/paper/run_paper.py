"""Reproduce the STEAM paper's protocol (Section IV) as far as the available policies allow.

For every map set (configs/*.yaml: random 64/96, mazes 64/80, warehouse 32..192, dense 40x40 mazes
32..160) run the policy with and without STEAM (alpha=0.3, gamma_time=gamma_dist=4, update every 5
steps) on the same episodes, then write

* results/<set>.json           per-episode records (pogema-toolbox layout), both arms;
* results/<set>.png            success rate / makespan / SoC vs agents (paper Fig. 3 style);
* results/paper_tables.md      Table-I-style comparison (mean ± 95% CI) and the agent-density table.

Each set is one ``EvalPlan`` (its config, ``eval_config.to_plan``, cut to ``--episodes`` per cell). A set
whose results file holds the same plan record (episodes, env, and per arm the policy, checkpoint by
content, dtype, the whole STEAM setting: every ``SteamConfig`` field and traced value) is reused; inside
a set the finished chunks are kept in ``<set>.json.partial`` (``resumable.PartialRun``, never mistaken
for a result) until the set is complete, so an interrupted run resumes at the episode it stopped in
(episode keys do not depend on chunking); a partial file of another plan is refused, naming what differs.
The tables add the paired ``STEAM - w/o`` difference (same map, agents and seed, hence the same task
and PRNG key). Every number comes from this run; the paper's own numbers are quoted in
experiments/results/paper.md.

    python experiments/paper/run_paper.py --policy greedy --episodes 32
    # the learned-policy counterpart: the default MAPF-GPT, sampled, bf16, the paper's denser cells,
    # with a paired table against an earlier run (per arm, over the episodes both played)
    python experiments/paper/run_paper.py --policy mapf-gpt --checkpoint checkpoints/mapf-gpt-2l64-cpu.msgpack \
        --dtype bfloat16 --sets random,mazes --episodes 32 --chunk-size 1 --out-dir experiments/paper/results_mapf_gpt_2l64 \
        --compare v2=experiments/paper/results_mapf_gpt_v2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

import yaml

from steam_jax import eval_config, eval_plan, evaluation, report, resumable, viz

HERE = Path(__file__).resolve().parent
SETS = ("random", "mazes", "warehouse", "dense_mazes")


def load(set_name: str, policy: str, checkpoint: str | None, dtype: str | None = None):
    text = (HERE / "configs" / f"{set_name}.yaml").read_text().replace("POLICY", policy)
    data = yaml.safe_load(text)
    for a in data["algorithms"].values():
        if checkpoint:  # a command-line path is the caller's, not relative to configs/
            a["checkpoint"] = str(Path(checkpoint).resolve())
        if dtype:
            a["dtype"] = dtype  # refused by parse_config for a policy without a network
    return eval_config.parse_config(data, HERE)


PAIRED_KEYS = ("CSR", "ISR", "SoC", "makespan", "agent_density")


def _agents(results):
    return sorted({r["env_grid_search"]["num_agents"] for r in results})


def _pick(results, alias, n):
    return [r for r in results if r["algorithm"] == alias and r["env_grid_search"]["num_agents"] == n]


def paired_table(results, base, steam):
    """Paired ``steam - base`` per agent count (episodes matched by map, agents and seed)."""
    rows = [([n], [(_pick(results, steam, n), _pick(results, base, n))]) for n in _agents(results)]
    return report.paired_table(["agents"], rows, ["STEAM - w/o"], PAIRED_KEYS, header=lambda p, k: f"{k} {p}")


def compare_table(results, earlier, name, aliases):
    """Paired ``this run - earlier run`` per arm and agent count, over the episodes both played (an
    earlier run with fewer episodes pairs on its episodes; same map, agents and seed = same task and key)."""
    rows = [([alias, n], [(_pick(results, alias, n), _pick(earlier, alias, n))]) for alias in aliases for n in _agents(results)]
    return report.paired_table(["arm", "agents"], rows, [f"this - {name}"], ("CSR", "ISR", "SoC", "agent_density"),
                               header=lambda p, k: f"{k} {p}")


def parse_compare(text: str) -> tuple[str, Path]:
    name, sep, d = text.partition("=")
    if not sep or not name or not d:
        raise SystemExit(f"--compare {text!r}: expected NAME=DIR (an earlier --out-dir)")
    if not Path(d).is_dir():
        raise SystemExit(f"--compare {text!r}: no directory {d}")
    return name, Path(d)


def set_plan(set_name: str, args) -> eval_plan.EvalPlan:
    """The set's plan: its config for ``--policy`` (``load``), the first ``--episodes`` of every cell."""
    cfg = load(set_name, args.policy, args.checkpoint, args.dtype)
    plan = eval_config.to_plan(cfg, chunk_size=args.chunk_size)
    return dataclasses.replace(plan, specs=first_per_cell(plan.specs, cell_episodes(set_name, args)))


def cell_episodes(set_name: str, args) -> int:
    return args.dense_episodes if (set_name == "dense_mazes" and args.dense_episodes) else args.episodes


def run_set(plan, path: Path, set_name: str) -> list:
    """The set's records: reused from ``path`` when it holds this plan, else evaluated (resuming from
    ``<set>.json.partial``), then written as ``{"plan": record, "results": records}``."""
    try:
        prepared = evaluation.prepare(plan)
        if path.exists():
            old = json.loads(path.read_text())
            if isinstance(old, dict) and not resumable.config_diff(old.get("plan"), prepared.record):
                print(f"[{set_name}] reusing {path}", file=sys.stderr)
                return old["results"]
        run = resumable.PartialRun.open(path, prepared.record, resume=True,
                                        wrap=lambda records: {"plan": prepared.record, "results": records})
    except ValueError as e:
        raise SystemExit(f"{set_name}: {e}") from None
    if run.num_done:
        print(f"[{set_name}] resuming from {run.path} ({run.num_done} episodes)", file=sys.stderr)
    return evaluation.evaluate(prepared, run=run)


def first_per_cell(specs, n):
    """The first n episodes (config order) of every agent count."""
    out, seen = [], {}
    for s in specs:
        if seen.get(s.num_agents, 0) < n:
            out.append(s)
            seen[s.num_agents] = seen.get(s.num_agents, 0) + 1
    return out


def table(rows_by_alias, base, steam):
    keys = [("CSR", "Success rate"), ("ISR", "ISR"), ("makespan", "Makespan"), ("SoC", "SoC"), ("runtime_per_step", "Runtime/step (ms)")]
    head = ["agents", "episodes"] + [f"{t} {arm}" for _, t in keys for arm in ("w/o", "w/STEAM")]
    b = {r["num_agents"]: r for r in rows_by_alias[base]}
    s = {r["num_agents"]: r for r in rows_by_alias[steam]}
    return report.markdown_table(head, ([n, b[n]["episodes"]] + [report.format_value(k, x[n][k]) for k, _ in keys for x in (b, s)]
                                        for n in sorted(b)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="greedy", choices=["greedy", "mapf-gpt"])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--episodes", type=int, default=32, help="episodes per (set, agent count) cell")
    ap.add_argument("--dense-episodes", type=int, default=None, help="episodes per cell for dense_mazes (default: --episodes)")
    ap.add_argument("--chunk-size", type=int, default=32)
    ap.add_argument("--out-dir", default=str(HERE / "results"))
    ap.add_argument("--dtype", default=None, choices=["float32", "bfloat16"], help="network compute dtype (mapf-gpt)")
    ap.add_argument("--compare", action="append", default=[], metavar="NAME=DIR",
                    help="add a paired table against an earlier run's results (its --out-dir), per arm")
    args = ap.parse_args(argv)
    sets = args.sets.split(",")
    compares = [parse_compare(c) for c in args.compare]
    if args.checkpoint and not Path(args.checkpoint).is_file():
        raise SystemExit(f"--checkpoint {args.checkpoint}: no such file")
    plans = {}
    for set_name in sets:  # every bad argument is an error before any compute
        if set_name not in SETS:
            raise SystemExit(f"unknown set {set_name!r}; expected {SETS}")
        try:
            plans[set_name] = set_plan(set_name, args)
            eval_plan.check_plan(plans[set_name])
        except ValueError as e:
            raise SystemExit(f"{set_name}: {e}") from e
    os.makedirs(args.out_dir, exist_ok=True)
    what = f" ({Path(args.checkpoint).name}, {args.dtype or 'float32'} compute)" if args.checkpoint else ""
    md = [f"# STEAM paper protocol: {args.policy}{what}\n"]
    density = []
    for set_name in sets:
        plan = plans[set_name]
        env_config, episodes = plan.env, cell_episodes(set_name, args)
        results = run_set(plan, Path(args.out_dir) / f"{set_name}.json", set_name)
        rows = evaluation.summarize(results, keys=("CSR", "ISR", "makespan", "SoC", "runtime_per_step", "agent_density"))
        by_alias = {}
        for r in rows:
            by_alias.setdefault(r["algorithm"], []).append(r)
        base, steam_alias = args.policy, args.policy + "-STEAM"
        md.append(f"## {set_name} ({env_config.max_episode_steps} steps, {episodes} episodes per row)\n")
        md.append("\n".join([table(by_alias, base, steam_alias), *report.steam_warnings(results)]) + "\n")
        md.append("Paired, same episodes and keys (mean ± 95% CI):\n\n" + paired_table(results, base, steam_alias) + "\n")
        for name, d in compares:
            f = d / f"{set_name}.json"
            if not f.is_file():  # said, not skipped silently
                md.append(f"(no `{f}` to compare with `{name}`)\n")
                continue
            md.append(f"Paired against `{name}` ({f}):\n\n"
                      + compare_table(results, json.loads(f.read_text())["results"], name, (base, steam_alias)) + "\n")
        viz.plot_vs_agents(rows, str(Path(args.out_dir) / f"{set_name}.png"), metrics=("CSR", "ISR", "makespan", "SoC"),
                           title=f"{set_name}: {args.policy} vs {args.policy}-STEAM ({episodes} episodes per point)")
        for rb, rs in zip(by_alias[base], by_alias[steam_alias]):
            density.append([set_name, rb["num_agents"], report.format_value("agent_density", rb["agent_density"]),
                            report.format_value("agent_density", rs["agent_density"])])
    md.append("## Local agent density (other agents within the 11x11 observation window, mean over agents and steps)\n")
    md.append(report.markdown_table(["set", "agents", "agent density (w/o)", "agent density (w/STEAM)"], density) + "\n")
    text = "\n".join(md)
    evaluation_path = Path(args.out_dir) / "paper_tables.md"
    evaluation_path.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
