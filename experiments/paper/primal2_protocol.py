"""The STEAM paper's PRIMAL2 protocol (Section IV, Table I), resumable per cell.

Sets (docs/primal2.md, "Protocol"):

* ``dense_mazes``: PRIMAL2's own maze generator (``maps.primal2_maze_map``: w = 40, so 43x43 with the
  obstacle border; density parameter d ~ U(0.3, 0.8) and wall components from PRIMAL2's training
  range 1..21, both drawn from each map's seed), episode e on map seed 1000 + e with task seed e;
  32/64/128/146/160 agents.
* ``warehouse``: the POGEMA benchmark ``wfi_warehouse`` (33x46, 192 start cells), task seeds 0..E-1;
  128/160/172/184/192 agents.

All cells: on_target ``finish`` (one-shot, as PRIMAL2's published tests and the paper's "all agents
reach their goals"), soft collisions, 256 steps, argmax actions unless the policy says otherwise. Arms
``P`` (alone), ``P+STEAM`` (paper defaults: alpha 0.3, gamma_time = gamma_dist = 4, every 5 steps),
``P+CS-PIBT`` and ``P+CS-PIBT+STEAM``; every arm of a row runs the same episodes with the same keys
(``evaluation.evaluate``: episode k gets ``fold_in(PRNGKey(0), k)``). The two paper arms run on every
cell first; the shield arms (``--shield-cells``) by default only on the two densest cells of each set.

Metrics per episode: CSR (success), ISR, makespan (= episode steps: the last arrival + 1, or the limit
when some agent never arrives), SoC (sum over agents of arrival step + 1, the limit for non-arrivals),
runtime per step, ``primal2_reward`` and ``primal2_reward_stale`` (PRIMAL2's reward per agent, plain
and stale; docs/primal2.md "Reward metrics"). Tables give mean +- 95% CI, with the paper's Table I
beside them.

Each (set, agents, arm) cell is one ``EvalPlan`` (``cell_plan``); a finished cell is one entry of
``--out`` with its plan record, written at once (atomically), so an interrupted run resumes where it
stopped; a stored cell of another plan (checkpoint by content, env, episodes, the whole STEAM setting:
every ``SteamConfig`` field and traced value) is refused before anything runs, naming what differs.
``--time-budget`` stops starting new cells after that many seconds; the script then names the missing cells.

    python experiments/paper/primal2_protocol.py --episodes 8 --time-budget 36000
    python experiments/paper/primal2_protocol.py --policy greedy --episodes 2 --agents 8,16 --out protocol.json
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import time
from pathlib import Path

from steam_jax import evaluation, maps, report, resumable
from steam_jax.env import EnvConfig
from steam_jax.eval_plan import Arm, EvalPlan
from steam_jax.steam import SteamConfig

AGENTS = {"dense_mazes": (32, 64, 128, 146, 160), "warehouse": (128, 160, 172, 184, 192)}
MAZE = dict(env_size=40, wall_components=(1, 21), obstacle_density=(0.3, 0.8))
MAZE_FIRST_SEED = 1000  # apart from the benchmark's validation seeds
MAX_STEPS = 256
ARMS = [  # (alias suffix, steam, shield)
    ("", False, None),
    ("+STEAM", True, None),
    ("+CS-PIBT", False, "cs-pibt"),
    ("+CS-PIBT+STEAM", True, "cs-pibt"),
]
KEYS = ("CSR", "ISR", "makespan", "SoC", "runtime_per_step", "primal2_reward", "primal2_reward_stale")
# The paper's Table I (PRIMAL2, 128 episodes per cell): (w/o, w/STEAM) pairs of (mean, 95% CI).
PAPER = {
    "dense_mazes": {
        32: dict(CSR=((1.00, 0.00), (1.00, 0.00)), makespan=((102.23, 3.29), (99.56, 3.93)),
                 runtime=((97.69, 2.64), (112.74, 1.38)), reward=((247.31, 12.10), (233.35, 11.24))),
        64: dict(CSR=((0.98, 0.02), (1.00, 0.00)), makespan=((148.65, 5.79), (139.05, 4.47)),
                 runtime=((206.27, 2.04), (232.13, 2.48)), reward=((389.53, 20.02), (360.97, 15.64))),
        128: dict(CSR=((0.53, 0.09), (0.75, 0.08)), makespan=((232.72, 5.23), (219.35, 5.58)),
                  runtime=((413.69, 3.21), (476.70, 43.20)), reward=((555.29, 23.79), (542.41, 20.20))),
        146: dict(CSR=((0.34, 0.08), (0.49, 0.09)), makespan=((247.08, 3.15), (239.27, 4.04)),
                  runtime=((617.82, 75.88), (623.97, 24.78)), reward=((596.80, 27.48), (574.56, 22.34))),
        160: dict(CSR=((0.19, 0.07), (0.34, 0.08)), makespan=((250.99, 2.29), (246.09, 3.20)),
                  runtime=((536.58, 10.96), (586.06, 24.44)), reward=((585.17, 27.41), (574.13, 23.02))),
    },
    "warehouse": {
        128: dict(CSR=((1.00, 0.00), (1.00, 0.00)), makespan=((141.00, 3.61), (128.63, 2.57)),
                  runtime=((317.29, 1.59), (378.87, 2.25)), reward=((365.90, 15.10), (320.79, 10.54))),
        160: dict(CSR=((1.00, 0.00), (1.00, 0.00)), makespan=((177.78, 4.19), (154.37, 3.06)),
                  runtime=((391.00, 1.80), (483.28, 2.74)), reward=((472.16, 15.37), (386.10, 11.79))),
        172: dict(CSR=((0.98, 0.02), (1.00, 0.00)), makespan=((191.30, 4.38), (168.50, 3.58)),
                  runtime=((425.17, 2.00), (525.41, 3.15)), reward=((505.45, 16.13), (423.75, 13.48))),
        184: dict(CSR=((0.92, 0.04), (0.98, 0.02)), makespan=((206.76, 4.87), (180.24, 3.56)),
                  runtime=((454.04, 2.17), (563.45, 3.36)), reward=((548.47, 16.65), (457.44, 12.59))),
        192: dict(CSR=((0.86, 0.06), (0.99, 0.01)), makespan=((213.67, 4.54), (186.80, 3.82)),
                  runtime=((467.21, 2.01), (556.97, 9.04)), reward=((561.11, 14.42), (472.95, 13.74))),
    },
}


def cell_specs(set_name: str, agents: int, episodes: int, first_seed: int = MAZE_FIRST_SEED) -> list:
    """The episodes of one cell; the same for every arm (and every agent count) of a set. Dense maze
    ``e`` has map seed ``first_seed + e`` (another ``first_seed`` gives a disjoint set of mazes)."""
    if set_name == "dense_mazes":
        out = []
        for e in range(episodes):
            s = first_seed + e
            out.append(evaluation.EpisodeSpec(f"primal2-maze-40-seed-{s}", _maze(s), agents, e))
        return out
    return evaluation.make_specs({"wfi_warehouse": maps.warehouse_map()}, [agents], range(episodes))


def parse_agent_cells(text: str) -> list[tuple[int, int]]:
    """``--agents`` of the scripts that play dense-maze cells: ``N:EPISODES[,N:EPISODES...]`` ->
    ``[(N, EPISODES), ...]``; anything else exits naming the text."""
    try:
        out = [tuple(int(x) for x in part.split(":")) for part in text.split(",")]
    except ValueError:
        raise SystemExit(f"--agents expects N:EPISODES[,N:EPISODES...], got {text!r}") from None
    if not out or any(len(c) != 2 or c[0] < 1 or c[1] < 1 for c in out):
        raise SystemExit(f"--agents expects positive N:EPISODES pairs, got {text!r}")
    return out


_MAZES: dict = {}


def _maze(seed: int) -> str:
    if seed not in _MAZES:
        _MAZES[seed] = maps.primal2_maze_map(seed, **MAZE)
    return _MAZES[seed]


def finish_metrics(rec: dict) -> dict:
    """Makespan and SoC of a one-shot ('finish') episode from pogema's finish metrics: ``steps`` ends
    at the last arrival (or the limit), ``ep_length`` = mean over agents of (arrival step + 1)."""
    m = rec["metrics"]
    m["makespan"] = m["steps"]
    m["SoC"] = m["ep_length"] * rec["env_grid_search"]["num_agents"]
    return rec


def plan(sets, agents_override, shield_cells: str):
    """Paper arms on every cell first (densest cells last within a set), then the shield arms."""
    jobs = []
    for arms in (ARMS[:2], ARMS[2:]):
        for s in sets:
            counts = agents_override or AGENTS[s]
            shielded = {"all": counts, "none": (), "densest2": tuple(sorted(counts)[-2:])}[shield_cells]
            for n in counts:
                for arm in arms:
                    if arm[2] is None or n in shielded:
                        jobs.append((s, n, arm))
    return jobs


def _checkpoint_for(policy: str, checkpoint: str | None) -> str | None:
    """The checkpoint the policy will load (its package default when none is given), or None."""
    if checkpoint is not None or policy in ("greedy", "lacam"):
        return checkpoint
    mod = {"mapf-gpt": "steam_jax.policies.mapf_gpt", "primal2": "steam_jax.policies.primal2.policy"}.get(policy)
    try:
        return importlib.import_module(mod).default_checkpoint() if mod else None
    except (ImportError, AttributeError, ValueError, FileNotFoundError):
        return None  # make_policy then raises its own message


def stored_cells(out: Path, wanted: dict) -> list:
    """Finished cells of an earlier (partial) run. A stored cell that ``wanted`` ((set, agents, arm) ->
    its ``EvalPlan``) asks for again must hold that plan's record, else the file is refused naming every
    field that differs (the STEAM setting's included)."""
    if not out.exists():
        return []
    cells = json.loads(out.read_text())["cells"]
    for c in cells:
        plan = wanted.get((c["set"], c["num_agents"], c["algorithm"]))
        if plan is None:
            continue
        try:
            diff = resumable.config_diff(c.get("plan"), evaluation.prepare(plan).record)
        except ValueError as e:
            raise SystemExit(str(e)) from None
        if diff:
            raise SystemExit(f"{out} was made with another setting; its cell {c['set']}-{c['num_agents']} "
                             f"{c['algorithm']} differs in " + "; ".join(diff) + "; pass another --out")
    return cells


def _paper_cell(set_name, n, arm_suffix, key):
    row = PAPER[set_name].get(n)
    col = {"": 0, "+STEAM": 1}.get(arm_suffix)
    if row is None or col is None:
        return report.MISSING
    return report.format_mean_ci(row[key][col], 2, "±")


def tables(cells, sets, policy: str) -> str:
    md = []
    for s in sets:
        recs = [r for c in cells if c["set"] == s for r in c["records"]]
        if not recs:
            continue
        rows = evaluation.summarize(recs, keys=KEYS)
        order = {policy + a[0]: i for i, a in enumerate(ARMS)}
        rows.sort(key=lambda r: (r["num_agents"], order.get(r["algorithm"], 99)))
        head = ["agents", "arm", "episodes", "success", "ISR", "makespan", "SoC", "runtime/step (ms)", "reward",
                "reward (stale)", "paper success", "paper makespan", "paper runtime (ms)", "paper reward"]
        body = [[r["num_agents"], r["algorithm"], r["episodes"], *[report.format_value(k, r[k]) for k in KEYS],
                 *[_paper_cell(s, r["num_agents"], r["algorithm"][len(policy):], k) for k in ("CSR", "makespan", "runtime", "reward")]]
                for r in rows]
        md += [f"### {s} (PRIMAL2 Table I beside ours)\n", report.markdown_table(head, body), *report.steam_warnings(recs), "",
               paired_table(recs, s, policy), ""]
    return "\n".join(md)


#: (arm, reference) suffix pairs of the paired table: STEAM's effect alone and under the shield, the shield's
PAIRS = (("+STEAM", ""), ("+CS-PIBT+STEAM", "+CS-PIBT"), ("+CS-PIBT", ""))
PAIRED_KEYS = ("CSR", "ISR", "makespan", "SoC", "primal2_reward_stale")


def paired_table(recs, set_name: str, policy: str) -> str:
    """Arm - reference per agent count over the same episodes (every arm of a row plays the same keys)."""
    rows = []
    for n in sorted({r["env_grid_search"]["num_agents"] for r in recs}):
        cell = [r for r in recs if r["env_grid_search"]["num_agents"] == n]
        pick = lambda alias: [r for r in cell if r["algorithm"] == alias]  # noqa: E731
        rows += [([n, f"{policy}{arm} - {policy}{ref}"], [(pick(policy + arm), pick(policy + ref))]) for arm, ref in PAIRS]
    heads = dict(zip(PAIRED_KEYS, ("success", "ISR", "makespan", "SoC", "reward (stale)")))
    table = report.paired_table(["agents", "arm - reference"], rows, [""], PAIRED_KEYS, header=lambda p, k: heads[k],
                                count_head="episodes",
                                fmt=lambda k, mc: report.format_diff(mc, 3 if k in ("CSR", "ISR") else 1, "±"))
    return f"Paired differences ({set_name}, mean ± 95% CI over episodes):\n\n" + table


def write_tables(text: str, missing: list, md: str | None) -> None:
    """Print the tables (and the cells the time budget left out); also write them to ``md``."""
    if missing:
        text += "\nNot run (time budget): " + ", ".join(missing) + "\n"
    print("\n" + text)
    if md:
        Path(md).write_text(text + "\n")


def add_common_args(ap, *, chunk_size: int, out: str) -> None:
    """The flags this script shares with primal2_lifelong.py."""
    ap.add_argument("--policy", default="primal2", help="registry name (default primal2)")
    ap.add_argument("--checkpoint", default=None, help="default: the policy's own default checkpoint")
    ap.add_argument("--episodes", type=int, default=8, help="episodes per cell")
    ap.add_argument("--sets", default="dense_mazes,warehouse")
    ap.add_argument("--max-steps", type=int, default=MAX_STEPS)
    ap.add_argument("--chunk-size", type=int, default=chunk_size)
    ap.add_argument("--time-budget", type=float, default=float("inf"), help="seconds; no new cell starts after this")
    ap.add_argument("--out", default=out)
    ap.add_argument("--md", default=None, help="also write the tables to this markdown file")


def check_common_args(args) -> list:
    """-> the sets; SystemExit naming a bad value."""
    sets = [s for s in args.sets.split(",") if s]
    for s in sets:
        if s not in AGENTS:
            raise SystemExit(f"unknown set {s!r}; choose from {sorted(AGENTS)}")
    if args.episodes < 1 or args.max_steps < 1 or args.chunk_size < 1:
        raise SystemExit("--episodes, --max-steps and --chunk-size must be >= 1")
    return sets


def parse_counts(text: str, flag: str) -> tuple:
    try:
        out = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise SystemExit(f"{flag} expects comma-separated integers, got {text!r}") from None
    if not out or any(n < 1 for n in out):
        raise SystemExit(f"{flag} must be positive, got {text!r}")
    return out


def cell_plan(cfg: EnvConfig, args, ckpt, set_name: str, n: int, alias: str, steam_on: bool, shield) -> EvalPlan:
    """One (set, agents, arm) cell: every arm of a set plays the same episodes with the same keys."""
    arm = Arm(alias, policy=args.policy, checkpoint=ckpt, steam=SteamConfig.paper() if steam_on else None, shield=shield)
    return EvalPlan(cfg, cell_specs(set_name, n, args.episodes), (arm,), chunk_size=min(args.chunk_size, args.episodes))


def run_cell(plan: EvalPlan, set_name: str) -> dict:
    t0 = time.time()
    try:
        prepared = evaluation.prepare(plan)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    res = evaluation.evaluate(prepared, progress=False)
    return {"set": set_name, "num_agents": plan.specs[0].num_agents, "algorithm": plan.arms[0].alias,
            "plan": prepared.record, "wall_s": round(time.time() - t0, 1),
            "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), "records": res}


def run_jobs(args, cfg: EnvConfig, jobs, out: Path, report_cell, post=None) -> tuple[list, list]:
    """Run the cells ``jobs`` ((set, agents, alias, steam_on, shield), in order) not finished in
    ``out`` (``stored_cells``), within ``--time-budget``; write ``out`` after each cell and hand it to
    ``report_cell`` (``post`` maps its records first). -> (all cells, names of the cells left out)."""
    ckpt = _checkpoint_for(args.policy, args.checkpoint)
    plans = {(s, n, alias): cell_plan(cfg, args, ckpt, s, n, alias, steam_on, shield) for s, n, alias, steam_on, shield in jobs}
    out.parent.mkdir(parents=True, exist_ok=True)
    cells = stored_cells(out, plans)
    done = {(c["set"], c["num_agents"], c["algorithm"]) for c in cells}
    t_start, missing = time.time(), []
    for key, plan in plans.items():
        if key in done:
            continue
        if time.time() - t_start > args.time_budget:
            missing.append(f"{key[0]}-{key[1]} {key[2]}")
            continue
        cell = run_cell(plan, key[0])
        if post is not None:
            cell["records"] = [post(r) for r in cell["records"]]
        cells.append(cell)
        evaluation.write_json_atomic(str(out), {"cells": cells})
        report_cell(cell)
    return cells, missing


def checkpoint_line(ckpt) -> str:
    """The checkpoint a run loaded, for the tables' header ('' for a policy without one)."""
    return f" (checkpoint `{Path(ckpt).name}`, sha256 {resumable.file_digest(ckpt)[:12]}…)" if ckpt else ""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(ap, chunk_size=16, out=str(Path(__file__).resolve().parent / "results" / "primal2_protocol.json"))
    ap.add_argument("--agents", default=None, help="comma-separated agent counts for every set (smoke tests)")
    ap.add_argument("--shield-cells", default="densest2", choices=["densest2", "all", "none"],
                    help="cells that also get the CS-PIBT arms")
    args = ap.parse_args(argv)
    sets = check_common_args(args)
    agents = parse_counts(args.agents, "--agents") if args.agents else None
    cfg = EnvConfig("soft", "finish", args.max_steps, 5)
    jobs = [(s, n, args.policy + suffix, steam_on, shield)
            for s, n, (suffix, steam_on, shield) in plan(sets, agents, args.shield_cells)]

    def report_cell(cell):
        row = evaluation.summarize(cell["records"], keys=("CSR", "makespan", "primal2_reward_stale"))[0]
        print(f"[{cell['set']}-{cell['num_agents']}] {cell['algorithm']}: success {row['CSR'][0]:.3f} makespan "
              f"{row['makespan'][0]:.1f} reward(stale) {row['primal2_reward_stale'][0]:.1f} ({cell['wall_s']:.0f} s)",
              flush=True)

    cells, missing = run_jobs(args, cfg, jobs, Path(args.out), report_cell, post=finish_metrics)
    text = (f"PRIMAL2 protocol, policy `{args.policy}`" + checkpoint_line(_checkpoint_for(args.policy, args.checkpoint))
            + f", {args.episodes} episodes per cell, finish, soft collisions, {args.max_steps} steps; ± = 95% CI. "
            "Paper columns: the STEAM paper's Table I (128 episodes, its own PRIMAL2 run; runtime on its machine).\n\n"
            + tables(cells, sets, args.policy))
    write_tables(text, missing, args.md)


if __name__ == "__main__":
    main()
