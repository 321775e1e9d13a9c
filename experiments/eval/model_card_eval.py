"""Benchmark table for a MAPF-GPT checkpoint's model card, with STEAM and the CS-PIBT shield.

Cells: benchmark random and mazes maps with 8/16/24/32/48/64 agents (first E maps, task seed 0) and
the warehouse with 32..192 agents (seeds 0..E-1); soft collisions, on_target nothing, 128 steps,
*sampled* actions (the official MAPF-GPT protocol). Arms on every cell, same episodes and, per
episode index, the same PRNG key: sampled greedy (reference), the checkpoint, the checkpoint + STEAM
(paper defaults). On mazes 32/48/64 and warehouse 96/128/192 also + CS-PIBT and + CS-PIBT + STEAM.

Each finished (set, agents, arm) cell is written to ``--out`` at once (atomically), and the episodes of
the cell in progress go to ``OUT.partial`` (``steam_jax.resumable.PartialRun``) after every chunk, so an
interrupted run resumes from its last finished episode; a file made with another checkpoint, episode
count or action mode is refused. ``--time-budget`` stops before starting a cell once that many seconds
have passed; the tables then list only finished cells and the script names the missing ones.

    python experiments/eval/model_card_eval.py --episodes 4 --time-budget 5400
    # the target cells first, model alone and + STEAM, 32 paired episodes, bf16 compute
    python experiments/eval/model_card_eval.py --episodes 32 --cells random-16,random-32,mazes-16,mazes-32,warehouse-64 \
        --arms model,model+STEAM --dtype bfloat16 --out experiments/results/model_card_targets_2l64.json

``--cells`` / ``--arms`` restrict the plan (names as in the tables: ``set-agents``; arm aliases). The
``+STEAM - model`` column is the mean per-episode difference over the episodes both arms played
(same map, task seed and PRNG key), with its 95% CI. ``--shield-cells all`` adds the CS-PIBT arms on
every cell (after the dense ones); ``--reuse FILE`` takes the cells this run lacks from a run of the
same setting with more episodes (episode k's task and key do not depend on the count);
``--compare FILE`` adds an earlier checkpoint's model CSR as a column, and the paired model −
earlier CSR / ISR over the episodes both played; ``--time-budget 0`` only
renders the tables of what is there.

    # the default checkpoint's grid: 16 episodes per cell, the 32-episode target cells reused,
    # an earlier checkpoint's model arm paired beside it
    python experiments/eval/model_card_eval.py --checkpoint checkpoints/mapf-gpt-2l64-cpu.msgpack \
        --episodes 16 --dtype bfloat16 --shield-cells all --reuse experiments/results/model_card_targets_2l64.json \
        --compare experiments/results/model_card_v2.json --compare experiments/results/model_card_targets_v2.json \
        --out experiments/results/model_card_2l64.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from steam_jax import evaluation, maps, report, resumable, tune
from steam_jax.env import EnvConfig
from steam_jax.eval_plan import Arm
from steam_jax.policies.mapf_gpt.checkpoint import default_checkpoint
from steam_jax.steam import SteamConfig

HERE = Path(__file__).resolve().parent
RESULTS = HERE.parent / "results"  # experiments/results: every script's outputs
AGENTS = {"random": (8, 16, 24, 32, 48, 64), "mazes": (8, 16, 24, 32, 48, 64), "warehouse": (32, 64, 96, 128, 160, 192)}
SHIELD_CELLS = {"mazes": (32, 48, 64), "warehouse": (96, 128, 192)}
# Official MAPF-GPT-2M CSR, 128 episodes per cell (Andreychuk et al. 2025, github.com/CognitiveAISystems/MAPF-GPT).
OFFICIAL_2M_CSR = {
    "random": (1, 1, 1, 1, 0.969, 0.820),
    "mazes": (0.922, 0.836, 0.727, 0.711, 0.539, 0.336),
    "warehouse": (1, 1, 0.977, 0.914, 0.578, 0.133),
}
ARMS = [  # (alias suffix or name, policy, steam, shield)
    ("greedy", "greedy", False, None),
    ("model", "mapf-gpt", False, None),
    ("model+STEAM", "mapf-gpt", True, None),
    ("model+CS-PIBT", "mapf-gpt", False, "cs-pibt"),
    ("model+CS-PIBT+STEAM", "mapf-gpt", True, "cs-pibt"),
]
KEYS = ("CSR", "ISR", "SoC", "makespan", "runtime_per_step")


def cell_specs(set_name: str, agents: int, episodes: int):
    m = maps.benchmark_maps(set_name)
    if set_name == "warehouse":
        return evaluation.make_specs(m, [agents], range(episodes))
    return evaluation.make_specs({k: m[k] for k in list(m)[:episodes]}, [agents], [0])


def plan(sets, cells=None, arms=None, shield_cells="dense"):
    """Work in the order that makes a partial run most useful: the model-card arms on every cell
    first, then the shield arms on the dense cells (SHIELD_CELLS), then (``shield_cells="all"``) the
    shield arms on the rest of the grid. ``cells`` ({"mazes-32", ...}) / ``arms`` (aliases) restrict
    it; named cells get every arm."""
    if shield_cells not in ("dense", "all"):
        raise ValueError(f"shield_cells must be 'dense' or 'all', not {shield_cells!r}")
    dense = lambda s, n: n in SHIELD_CELLS.get(s, ())  # noqa: E731
    groups = [(ARMS[:3], lambda s, n: True), (ARMS[3:], dense)]
    if shield_cells == "all" or cells is not None:
        groups.append((ARMS[3:], lambda s, n: not dense(s, n)))
    jobs = []
    for group, where in groups:
        for s in sets:
            for n in AGENTS[s]:
                if (cells is not None and f"{s}-{n}" not in cells) or not where(s, n):
                    continue
                jobs += [(s, n, arm) for arm in group if arms is None or arm[0] in arms]
    return jobs


def parse_cells(text: str | None):
    """'random-16,mazes-32' -> ({'random-16', 'mazes-32'}, the sets they use); None -> (None, None)."""
    if not text:
        return None, None
    cells = [c.strip() for c in text.split(",") if c.strip()]
    for c in cells:
        set_name, _, n = c.rpartition("-")
        if set_name not in AGENTS or not n.isdigit() or int(n) not in AGENTS[set_name]:
            raise SystemExit(f"unknown cell {c!r}: expected SET-AGENTS with SET in {sorted(AGENTS)} and "
                             f"AGENTS one of its columns {AGENTS}")
    return set(cells), sorted({c.rpartition("-")[0] for c in cells}, key=list(AGENTS).index)


def cell_records(records, set_name: str, n: int) -> list:
    """The records of one (set, agents) cell, every arm."""
    return [r for r in records if r["env_grid_search"]["set"] == set_name and r["env_grid_search"]["num_agents"] == n]


def paired_diff(records, set_name: str, n: int, arm: str, ref: str):
    """Mean and 95% CI of ``arm - ref`` CSR / ISR over the episodes both played (same map and seed)."""
    cell = cell_records(records, set_name, n)
    return evaluation.paired_differences([r for r in cell if r["algorithm"] == arm],
                                         [r for r in cell if r["algorithm"] == ref], ("CSR", "ISR"))


def load_records(out: Path, setting: dict) -> list:
    """Records of an earlier (partial) run to resume; a file made with another setting is refused."""
    if not out.exists():
        return []
    data = json.loads(out.read_text())
    if data["setting"] != setting:
        raise SystemExit(f"{out} was made with {data['setting']}, not {setting}; pass another --out")
    return data["records"]


def cell_key(r) -> tuple:
    """(set, agents, arm) of a record: the unit a run finishes, resumes and reuses."""
    return r["env_grid_search"]["set"], r["env_grid_search"]["num_agents"], r["algorithm"]


def reuse_records(paths, setting: dict, have: set) -> list:
    """Cells finished by another run of the same checkpoint, action mode and dtype with at least as
    many episodes (e.g. 32-episode target cells) that ``have`` lacks: their records as
    they are. Episode k's task and key do not depend on the cell's episode count, so the first E
    episodes of a longer run are exactly this run's; the tables show each row's own count."""
    out = []
    for path in paths:
        data = json.loads(Path(path).read_text())
        other = dict(data["setting"])
        if {k: v for k, v in other.items() if k != "episodes"} != {k: v for k, v in setting.items() if k != "episodes"}:
            raise SystemExit(f"--reuse {path} was made with {other}, not {setting} (episodes aside)")
        if other["episodes"] < setting["episodes"]:
            raise SystemExit(f"--reuse {path} has {other['episodes']} episodes per cell, fewer than --episodes "
                             f"{setting['episodes']}")
        new = [r for r in data["records"] if cell_key(r) not in have]
        have = have | {cell_key(r) for r in new}
        out += new
    return out


def earlier_rows(paths) -> dict:
    """(set, agents) -> (label, summary row, records) of the earlier checkpoint's model arm, from
    ``--compare`` files (model_card_eval outputs); per cell the file with the most episodes wins. The
    records pair with this run's (an episode's map, agents and seed fix its task and key)."""
    out = {}
    for path in paths:
        data = json.loads(Path(path).read_text())
        label = data["setting"]["checkpoint"].removesuffix(".msgpack")
        for s in AGENTS:
            recs = [r for r in data["records"] if r["env_grid_search"]["set"] == s and r["algorithm"] == "model"]
            for row in evaluation.summarize(recs, keys=("CSR", "ISR")):
                key = (s, row["num_agents"])
                if key not in out or row["episodes"] > out[key][1]["episodes"]:
                    out[key] = (label, row, [r for r in recs if r["env_grid_search"]["num_agents"] == row["num_agents"]])
    return out


def model_card_table(records, set_name: str, earlier: dict | None = None) -> str:
    in_set = [x for x in records if x["env_grid_search"]["set"] == set_name]
    rows = {(r["algorithm"], r["num_agents"]): r for r in evaluation.summarize(in_set, keys=KEYS)}
    earlier = earlier or {}
    head = ["agents", "episodes (model)", "greedy CSR", "greedy ISR", "model CSR", "model ISR", "model SoC",
            "+STEAM CSR", "+STEAM ISR", "+STEAM SoC", "+STEAM - model CSR (paired)", "+STEAM - model ISR (paired)"]
    head += ["earlier checkpoint CSR (episodes)", "model - earlier CSR, ISR (paired, pairs)"] if earlier else []
    head += ["official 2M CSR"]
    out = []
    for i, n in enumerate(AGENTS[set_name]):
        g, b, s = (rows.get((a, n)) for a in ("greedy", "model", "model+STEAM"))
        if b is None:
            continue
        f = lambda r, k: report.format_value(k, r[k]) if r is not None else report.MISSING  # noqa: E731
        d = paired_diff(records, set_name, n, "model+STEAM", "model")
        cells = [n, b["episodes"], f(g, "CSR"), f(g, "ISR"), f(b, "CSR"), f(b, "ISR"), f(b, "SoC"),
                 f(s, "CSR"), f(s, "ISR"), f(s, "SoC")]
        cells += [report.format_diff(d[k]) if d else report.MISSING for k in ("CSR", "ISR")]
        if earlier:
            e = earlier.get((set_name, n))
            p = (evaluation.paired_differences([r for r in cell_records(records, set_name, n) if r["algorithm"] == "model"],
                                               e[2], ("CSR", "ISR")) if e else None)
            cells += [f"{e[0]}: {f(e[1], 'CSR')} ({e[1]['episodes']})" if e else report.MISSING,
                      f"{report.format_diff(p['CSR'])}, {report.format_diff(p['ISR'])} ({p['n']})" if p else report.MISSING]
        out.append(cells + [f"{OFFICIAL_2M_CSR[set_name][i]:.3f}"])
    return report.markdown_table(head, out)


SHIELD_PAIRS = (("model+CS-PIBT", "model"), ("model+CS-PIBT+STEAM", "model+CS-PIBT"),
                ("model+CS-PIBT+STEAM", "model+STEAM"))


def shield_paired_table(records, set_name: str) -> str:
    """Paired CSR / ISR differences between the shield arms, per agent count: what the shield adds to
    the model, what STEAM adds on top of the shield, and the shield under STEAM (same episodes and keys)."""
    names = [f"{a.removeprefix('model+')} − {b.removeprefix('model+')}" for a, b in SHIELD_PAIRS]
    rows = []
    for n in AGENTS[set_name]:
        cell = cell_records(records, set_name, n)
        pick = lambda alias: [r for r in cell if r["algorithm"] == alias]  # noqa: E731
        rows.append(([n], [(pick(a), pick(b)) for a, b in SHIELD_PAIRS]))
    return report.paired_table(["agents"], rows, names, ("CSR", "ISR"))


STEAM_PAIRS = (("model+STEAM", "model"), ("model+CS-PIBT+STEAM", "model+CS-PIBT"))


def never_worse(d) -> bool:
    """The grid's rule for one paired ISR difference (mean, CI half-width): its CI's upper bound is
    above 0, or its mean is at least -0.01."""
    return d[0] + d[1] > 0 or d[0] >= -0.01


def steam_gain_table(records, against=None) -> str:
    """What STEAM adds, per cell: paired ISR of STEAM - model and of CS-PIBT + STEAM - CS-PIBT, whether
    each passes ``never_worse``, and the mean of the per-cell differences over the grid (the cells
    with both arms). ``against``: the records of another result file (another STEAM setting, same
    episodes), whose per-cell means stand beside and whose grid mean is taken over the cells both have."""
    head = ["cell"]
    for a, b in STEAM_PAIRS:
        name = f"{a.removeprefix('model+')} − {b.removeprefix('model+')} ISR"
        head += [name, "never worse"] + ([f"{name}, other file"] if against is not None else [])
    rows, sums = [], {pair: [[], []] for pair in STEAM_PAIRS}
    for s, agents in AGENTS.items():
        for n in agents:
            row, any_pair = [f"{s}-{n}"], False
            for pair in STEAM_PAIRS:
                d = paired_diff(records, s, n, *pair)
                o = paired_diff(against, s, n, *pair) if against is not None else None
                if d:
                    any_pair = True
                    sums[pair][0].append(d["ISR"][0])
                    if o:
                        sums[pair][1].append(o["ISR"][0])
                row += [report.format_diff(d["ISR"]) if d else report.MISSING,
                        ("yes" if never_worse(d["ISR"]) else "**NO**") if d else report.MISSING]
                if against is not None:
                    row.append(f"{o['ISR'][0]:+.3f}" if o else report.MISSING)
            if any_pair:
                rows.append(row)
    mean = ["grid mean"]
    for pair in STEAM_PAIRS:
        this, other = sums[pair]
        mean += [f"{sum(this) / len(this):+.3f} ({len(this)} cells)" if this else report.MISSING, ""]
        if against is not None:
            mean.append(f"{sum(other) / len(other):+.3f} ({len(other)} cells)" if other else report.MISSING)
    return report.markdown_table(head, rows + [mean])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=None, help="MAPF-GPT msgpack (default: the package default)")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--sets", default="random,mazes,warehouse")
    ap.add_argument("--action-mode", default="sample", choices=["argmax", "sample"])
    ap.add_argument("--time-budget", type=float, default=float("inf"), help="seconds; no new cell starts after this")
    ap.add_argument("--out", default=str(RESULTS / "model_card.json"))
    ap.add_argument("--md", default=None, help="also write the tables to this markdown file")
    ap.add_argument("--cells", default=None, help="only these cells, e.g. random-16,mazes-32 (overrides --sets)")
    ap.add_argument("--arms", default=None, help=f"only these arms, from {[a[0] for a in ARMS]}")
    ap.add_argument("--shield-cells", default="dense", choices=["dense", "all"],
                    help="CS-PIBT arms on the dense cells only (mazes 32-64, warehouse 96-192) or on every cell")
    ap.add_argument("--reuse", action="append", default=[],
                    help="take the cells this run lacks from FILE (same checkpoint, action mode and dtype, >= episodes)")
    ap.add_argument("--chunk-size", type=int, default=None,
                    help="episodes per jitted call (changes no result). Default: 1 for MAPF-GPT, so every episode "
                         "stops at its own end instead of running until the chunk's longest one is done (the network "
                         "dominates a step, and costs the same per agent-step alone as in a batch); the whole cell for greedy")
    ap.add_argument("--compare", action="append", default=[],
                    help="an earlier checkpoint's model_card_eval output: its model CSR becomes a column, and this "
                         "checkpoint's paired difference from it over the episodes both played another")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"], help="MAPF-GPT compute dtype")
    ap.add_argument("--gain-against", default=None, metavar="FILE",
                    help="another result file of this script (another STEAM setting, same episodes): its STEAM gains "
                         "per cell and over the grid beside these")
    ap.add_argument("--steam-config", default=None, metavar="FILE",
                    help="the STEAM arms' setting, a file `steam-jax tune` writes (default: SteamConfig())")
    args = ap.parse_args(argv)
    if args.chunk_size is not None and args.chunk_size < 1:
        raise SystemExit(f"--chunk-size must be >= 1, got {args.chunk_size}")
    cells, cell_sets = parse_cells(args.cells)
    arms = None
    if args.arms:
        arms = {a.strip() for a in args.arms.split(",") if a.strip()}
        unknown = sorted(arms - {a[0] for a in ARMS})
        if unknown:
            raise SystemExit(f"unknown arm(s) {unknown}; choose from {[a[0] for a in ARMS]}")
    sets = cell_sets or [s for s in args.sets.split(",") if s]
    for s in sets:
        if s not in AGENTS:
            raise SystemExit(f"unknown set {s!r}; choose from {sorted(AGENTS)}")
    ckpt = args.checkpoint or default_checkpoint()
    setting = {"checkpoint": Path(ckpt).name, "sha256": resumable.file_digest(ckpt), "episodes": args.episodes,
               "action_mode": args.action_mode}
    if args.dtype != "float32":  # float32 files written before the flag existed stay resumable
        setting["dtype"] = args.dtype
    try:
        steam = tune.load_steam_config(args.steam_config) if args.steam_config else SteamConfig()
    except ValueError as e:
        raise SystemExit(str(e)) from None
    if args.steam_config:  # every field, so a file made with another setting is refused on resume
        setting["steam_config"] = tune.config_fields(steam)
    out = Path(args.out)
    records = load_records(out, setting)
    done = {cell_key(r) for r in records}
    try:  # the cell in progress: its finished episodes, kept after every chunk
        partial = resumable.PartialRun.open(out, setting, resume=True)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    imported = reuse_records(args.reuse, setting, done)
    if imported:
        records += imported
        done |= {cell_key(r) for r in imported}
        evaluation.write_json_atomic(str(out), {"setting": setting, "records": records})
        print(f"imported {len(imported)} records from {args.reuse}", flush=True)
    cfg = EnvConfig("soft", "nothing", 128, 5)
    t_start = time.time()
    jobs = plan(sets, cells, arms, args.shield_cells)
    missing = []
    for set_name, n, (alias, policy, steam_on, shield) in jobs:
        if (set_name, n, alias) in done:
            continue
        if time.time() - t_start > args.time_budget:
            missing.append(f"{set_name}-{n} {alias}")
            continue
        arm = evaluation.build_arm(Arm(alias, policy, checkpoint=ckpt if policy == "mapf-gpt" else None,
                                       dtype=args.dtype if policy == "mapf-gpt" else None,
                                       steam=steam if steam_on else None, shield=shield), cfg)
        t0 = time.time()
        name = f"{set_name}-{n} {alias}"
        earlier = partial.done(name)
        if earlier:
            print(f"[{set_name}-{n}] {alias}: resuming after {len(earlier)} of {args.episodes} episodes", flush=True)
        res = evaluation.evaluate_policy(cfg, arm.policy, arm.params, cell_specs(set_name, n, args.episodes), algorithm=alias,
                                         chunk_size=args.chunk_size or (1 if policy == "mapf-gpt" else args.episodes),
                                         filters=arm.filters, action_mode=args.action_mode, progress=False,
                                         done=earlier, on_chunk=lambda new, name=name: partial.add(name, new))
        for r in res:
            r["env_grid_search"]["set"] = set_name
        records += res
        evaluation.write_json_atomic(str(out), {"setting": setting, "records": records})
        partial.drop(name)  # the cell is in OUT now
        rows = evaluation.summarize(res, keys=("CSR", "ISR"))
        print(f"[{set_name}-{n}] {alias}: CSR {rows[0]['CSR'][0]:.3f} ISR {rows[0]['ISR'][0]:.3f} ({time.time() - t0:.0f} s)", flush=True)

    md = [f"Checkpoint `{setting['checkpoint']}` (sha256 {setting['sha256'][:12]}…), {args.episodes} episodes per cell "
          "(more where a row's episodes column says so), "
          f"{args.action_mode} actions, {args.dtype} compute; ± = 95% CI over episodes.\n"]
    earlier = earlier_rows(args.compare)
    for s in sets:
        md += [f"### {s}\n", model_card_table(records, s, earlier), ""]
    # A shield table for every cell that has shield records (the dense cells, or the whole grid).
    shielded = {(r["env_grid_search"]["set"], r["env_grid_search"]["num_agents"]) for r in records if "CS-PIBT" in r["algorithm"]}
    shield_recs = [r for r in records if (r["env_grid_search"]["set"], r["env_grid_search"]["num_agents"]) in shielded
                   and r["algorithm"] != "greedy"]
    for s in sets:
        sub = [r for r in shield_recs if r["env_grid_search"]["set"] == s]
        if sub:
            order = {a[0]: i for i, a in enumerate(ARMS)}
            rows = sorted(evaluation.summarize(sub, keys=KEYS), key=lambda r: (r["num_agents"], order[r["algorithm"]]))
            md += [f"### {s}: STEAM vs CS-PIBT\n", report.summary_table(rows, keys=KEYS), "",
                   "Paired (same episodes and keys, mean ± 95% CI):\n", shield_paired_table(records, s), ""]
    against = json.loads(Path(args.gain_against).read_text())["records"] if args.gain_against else None
    md += ["### What STEAM adds, per cell (paired ISR; never worse: CI upper bound > 0 or mean >= -0.01)\n",
           steam_gain_table(records, against), ""]
    if missing:
        md.append("Not run yet (time budget): " + ", ".join(missing))
    text = "\n".join(md)
    print("\n" + text)
    if args.md:
        Path(args.md).write_text(text + "\n")


if __name__ == "__main__":
    main()
