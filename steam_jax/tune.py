"""Tuning STEAM for a policy, a map family and a filter stack, then checking the pick on held-out maps.

``run(TuneSetup)`` plays two splits of generated maps. Neither split is a benchmark set: map seeds
start at ``MIN_MAP_SEED``, and the two seed ranges must not overlap.

* **Tuning split.** Every candidate setting runs on the same episodes. A candidate is a module set
  (spatial / temporal / emergent) and a point of the grid over STEAM's traced params. The whole grid
  of one module set is one plan arm (``Arm(sweep=grid)``), so it runs in one compiled function. The
  module switches are static, so each module set is one more compiled arm: there are at most 7, and
  the default is the default setting's set alone. The default setting is always a candidate: its
  module set joins the list, and its value joins every swept list.
* **Selection rule.** It is fixed before any number is seen (``RULE``). The highest tuning-split mean
  ISR wins. An exact tie goes to the higher mean CSR, then to the default setting, then to the first
  candidate in grid order (module sets as listed, then the Cartesian grid order of
  ``sweep.grid_settings``).
* **Held-out split.** Other map seeds, the same agent counts and task seeds. Three arms run on it:
  the policy without STEAM, the default setting and the tuned one (the latter two are one arm when
  the pick is the default). ``evaluation.paired_differences`` gives each paired difference, with its
  95 % CI and a verdict: better, worse, or no significant difference (the CI contains 0).

``document`` is the result in JSON: the full tuned ``SteamConfig`` (``steam_config``, every field),
what it was tuned for (policy, filters, action selection, env, family, agents, task seeds), both
splits with their episode counts, the rule, the grid, the whole tuning table, the pick, the
validation and both plans' records. ``write`` stores it atomically. ``load_steam_config`` reads it
back; ``steam-jax eval --steam-config FILE`` and an eval config's ``steam: FILE`` use it. It refuses
a file whose ``steam_config`` fields are not exactly ``SteamConfig``'s. The traced ``SteamParams``
are ``SteamConfig`` fields of the same names.

Every check runs before anything is compiled, and each raises a ValueError that names the problem.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from steam_jax.env import EnvConfig
from steam_jax.eval_plan import Arm, EvalPlan, arm_steam_config, make_specs

FORMAT = "steam-jax-steam-config/1"
MODULES = ("spatial", "temporal", "emergent")
#: map families with a seed (the warehouse is one fixed map: it has no second split)
FAMILIES = ("random", "maze", "primal2-maze")
#: generator seeds 0..127 make the MAPF-GPT benchmark's validation maps (docs/maps.md)
MIN_MAP_SEED = 128
RULE = ("maximise the tuning split's mean ISR; exact ties: higher mean CSR, then the default setting, then "
        "the first candidate in grid order (module sets as listed, then the Cartesian grid order)")
#: the direction of "better" for the validation's verdicts
HIGHER_IS_BETTER = {"ISR": True, "CSR": True, "SoC": False, "ep_length": False}


@dataclass(frozen=True)
class Split:
    """Map seeds ``first_seed .. first_seed + count - 1`` of the family."""

    first_seed: int
    count: int

    @property
    def seeds(self) -> range:
        return range(self.first_seed, self.first_seed + self.count)


@dataclass(frozen=True)
class TuneSetup:
    """One tuning job.

    Attributes:
      env: the env both splits run in (``on_target`` 'nothing' or 'finish': the rule reads ISR/CSR).
      family: the map family, as an eval config's generator source without ``count`` / ``first_seed``
        (``family(...)`` builds one): ``{generator: random | maze, height, width, density}`` or
        ``{generator: primal2-maze, size, density}``.
      tuning, held_out: the two splits (disjoint seed ranges, seeds >= ``MIN_MAP_SEED``).
      agents, task_seeds: every map of both splits is played with each agent count and task seed.
      arm: the policy, its filters and its action selection, without STEAM; its alias names the
        baseline arm (the STEAM arms add ``-STEAM...`` to it).
      default: the default STEAM setting: a candidate, the reference of the validation, and the
        static fields of every candidate.
      grid: ``{SteamParams field: values}``, swept in one compiled function per module set.
      modules: module sets to try, each a tuple of ``MODULES`` names (empty: the default's alone).
      chunk_size: episodes per jitted call (changes no result).
    """

    env: EnvConfig
    family: dict
    tuning: Split
    held_out: Split
    agents: tuple
    task_seeds: tuple
    arm: Arm
    default: Any
    grid: dict
    modules: tuple = ()
    chunk_size: int = 64


def family(name: str, *, size: int = 20, height: int | None = None, width: int | None = None,
           density: float = 0.3) -> dict:
    """The family source of ``name`` (``FAMILIES``) at this size and density."""
    if name not in FAMILIES:
        raise ValueError(f"unknown map family {name!r}; expected one of {', '.join(FAMILIES)} (the warehouse is "
                         "one fixed map, so it has no held-out split)")
    if name == "primal2-maze":
        if height is not None or width is not None:
            raise ValueError("the primal2-maze family makes square maps: give its size (PRIMAL2's world size), "
                             "not a height or width")
        return {"generator": name, "size": size, "density": density}
    return {"generator": name, "height": height or size, "width": width or size, "density": density}


def parse_modules(text: str) -> tuple[tuple[str, ...], ...]:
    """``'all,spatial+emergent'`` -> ``(('spatial', 'temporal', 'emergent'), ('spatial', 'emergent'))``."""
    out = []
    for item in str(text).split(","):
        item = item.strip()
        names = MODULES if item == "all" else tuple(n.strip() for n in item.split("+") if n.strip())
        out.append(names)
    return tuple(out)


def module_set(cfg) -> tuple[str, ...]:
    """The modules ``cfg`` switches on, in ``MODULES`` order."""
    return tuple(m for m in MODULES if getattr(cfg, m))


def _check_modules(modules) -> tuple[tuple[str, ...], ...]:
    seen = []
    for mods in modules:
        bad = [m for m in mods if m not in MODULES]
        if bad:
            raise ValueError(f"unknown STEAM module(s) {bad} in the module sets; expected '+'-joined names from "
                             f"{', '.join(MODULES)}, or 'all'")
        if not mods:
            raise ValueError("an empty module set is the policy without STEAM, which the validation compares "
                             "against anyway; give at least one module per set")
        mods = tuple(m for m in MODULES if m in mods)
        if mods in seen:
            raise ValueError(f"module set {'+'.join(mods)} is listed twice")
        seen.append(mods)
    return tuple(seen)


def _check_split(name: str, split: Split) -> None:
    for what, v, low in (("first seed", split.first_seed, MIN_MAP_SEED), ("map count", split.count, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            extra = (f" (seeds 0..{MIN_MAP_SEED - 1} make the benchmark's validation maps, which tuning never uses)"
                     if what == "first seed" else "")
            raise ValueError(f"the {name} split's {what} must be an integer >= {low}, got {v!r}{extra}")


def check(setup: TuneSetup) -> TuneSetup:
    """``setup`` checked (ValueError naming the problem) and normalised: the module sets deduplicated
    in ``MODULES`` order, the default set to the env (``eval_plan.arm_steam_config``), the grid as
    float tuples with the default's values joined."""
    from steam_jax import sweep
    from steam_jax.steam import SteamConfig

    if not isinstance(setup.env, EnvConfig):
        raise ValueError(f"env must be an EnvConfig, got {type(setup.env).__name__}")
    if setup.env.on_target == "restart":
        raise ValueError("tuning selects by ISR and CSR, which lifelong (on_target 'restart') episodes do not "
                         "have; tune under 'nothing' or 'finish'")
    if not isinstance(setup.family, dict):
        raise ValueError(f"family must be a generator source dict (tune.family), got {setup.family!r}")
    if setup.family.get("generator") not in FAMILIES:
        family(str(setup.family.get("generator")))  # raises, naming the families
    if {"count", "first_seed"} & set(setup.family):
        raise ValueError("the family's count and first seed are the splits' (Split), not the family's")
    _check_split("tuning", setup.tuning)
    _check_split("held-out", setup.held_out)
    t, h = setup.tuning.seeds, setup.held_out.seeds
    if max(t.start, h.start) < min(t.stop, h.stop):
        raise ValueError(f"the held-out split (map seeds {h.start}..{h.stop - 1}) overlaps the tuning split "
                         f"(map seeds {t.start}..{t.stop - 1}); give the held-out maps other seeds")
    agents, seeds = tuple(setup.agents), tuple(setup.task_seeds)
    if not agents or not seeds:
        raise ValueError("tuning needs at least one agent count and one task seed")
    if setup.held_out.count * len(agents) * len(seeds) < 2:
        raise ValueError("a paired 95 % CI needs at least 2 held-out episodes (held-out maps x agent counts x "
                         "task seeds)")
    if not isinstance(setup.arm, Arm):
        raise ValueError(f"arm must be an eval_plan.Arm, got {type(setup.arm).__name__}")
    if setup.arm.steam is not None or setup.arm.sweep:
        raise ValueError("the arm is the policy without STEAM (tuning adds STEAM to it itself); give it no steam "
                         "config and no sweep")
    if not isinstance(setup.default, SteamConfig):
        raise ValueError(f"default must be a SteamConfig, got {type(setup.default).__name__}")
    default = arm_steam_config(setup.default, setup.env.max_episode_steps, setup.env.on_target)
    if not module_set(default):
        raise ValueError("the default STEAM setting switches every module off; switch at least one on")
    modules = _check_modules(setup.modules)
    if module_set(default) not in modules:
        modules += (module_set(default),)
    grid = dict(setup.grid)
    sweep.grid_settings(grid)  # empty grid, unknown field, bad values
    grid = {k: tuple(float(v) for v in vals) for k, vals in grid.items()}
    for k, vals in grid.items():
        if len(set(vals)) != len(vals):
            raise ValueError(f"the grid lists a value of {k} twice: {list(vals)}")
    grid = {k: vals + (() if getattr(default, k) in vals else (float(getattr(default, k)),)) for k, vals in grid.items()}
    for mods in modules:  # every candidate is a valid SteamConfig (e.g. penalty > 0), before any compute
        for setting in sweep.grid_settings(grid)[1]:
            candidate_config(default, mods, setting)
    return dataclasses.replace(setup, agents=agents, task_seeds=seeds, default=default, grid=grid, modules=modules)


def split_specs(setup: TuneSetup):
    """The episodes of both splits, ``(tuning, held_out)``; ValueError when a held-out map has the text
    of a tuning map (different seeds that make the same map)."""
    from steam_jax.eval_config import resolve_maps

    found = [resolve_maps({**setup.family, "count": s.count, "first_seed": s.first_seed})
             for s in (setup.tuning, setup.held_out)]
    tuning_text = {m: name for name, m in found[0].items()}
    for name, m in found[1].items():
        if m in tuning_text:
            raise ValueError(f"held-out map {name} is the same map as tuning map {tuning_text[m]}: this family makes "
                             "equal maps from different seeds here (raise the size or the density)")
    return tuple(make_specs(f, setup.agents, setup.task_seeds) for f in found)


def _steam_arm(setup: TuneSetup, alias: str, cfg, sweep=()) -> Arm:
    return dataclasses.replace(setup.arm, alias=alias, steam=cfg, sweep=sweep)


def candidate_config(default, modules: Sequence[str], setting: dict):
    """The default setting with ``modules`` switched on (the others off) and ``setting``'s values."""
    return dataclasses.replace(default, **{m: m in modules for m in MODULES}, **setting)


def tuning_arm_alias(setup: TuneSetup, modules) -> str:
    return f"{setup.arm.alias}-STEAM({'+'.join(modules)})"


def tuning_plan(setup: TuneSetup, specs) -> EvalPlan:
    """One arm per module set, each sweeping the whole grid (one compiled function per arm)."""
    arms = [_steam_arm(setup, tuning_arm_alias(setup, mods), candidate_config(setup.default, mods, {}), setup.grid)
            for mods in setup.modules]
    return EvalPlan(setup.env, specs, tuple(arms), chunk_size=setup.chunk_size)


def aliases(setup: TuneSetup) -> tuple[str, str, str]:
    """The held-out arms' aliases: (without STEAM, the default setting, the tuned setting)."""
    a = setup.arm.alias
    return a, a + "-STEAM", a + "-STEAM-tuned"


def held_out_plan(setup: TuneSetup, specs, tuned) -> EvalPlan:
    """The policy without STEAM, the default setting and (when it differs) the tuned one."""
    base, default, tuned_alias = aliases(setup)
    arms = [setup.arm, _steam_arm(setup, default, setup.default)]
    if tuned != setup.default:
        arms.append(_steam_arm(setup, tuned_alias, tuned))
    return EvalPlan(setup.env, specs, tuple(arms), chunk_size=setup.chunk_size)


def table_keys(env: EnvConfig) -> tuple[str, ...]:
    """The metrics of the tables: the rule's ISR and CSR, and the cost pogema defines for the mode."""
    return ("ISR", "CSR", "SoC") if env.on_target == "nothing" else ("ISR", "CSR", "ep_length")


def tuning_table(setup: TuneSetup, results) -> list[dict]:
    """One row per candidate, in grid order: its modules, setting, record algorithm, episodes, mean ±
    CI of ``table_keys`` and whether it is the default setting."""
    from steam_jax import sweep

    labels, settings = sweep.grid_settings(setup.grid)
    default_mods = module_set(setup.default)
    default_setting = {k: float(getattr(setup.default, k)) for k in setup.grid}
    rows = []
    for mods in setup.modules:
        alias = tuning_arm_alias(setup, mods)
        for row in sweep.summarize_settings(results, labels, settings, alias, keys=table_keys(setup.env)):
            rows.append({"modules": list(mods), "setting": row["setting"], "algorithm": alias + row["label"],
                         "episodes": row["episodes"], **{k: list(row[k]) for k in table_keys(setup.env)},
                         "default": mods == default_mods and row["setting"] == default_setting})
    return rows


def choose(rows: Sequence[dict]) -> int:
    """The index of the row ``RULE`` picks."""
    from steam_jax import sweep

    best = sweep.best_setting(list(rows), key=lambda r: (r["ISR"][0], r["CSR"][0], r["default"]))
    return next(i for i, r in enumerate(rows) if r is best)


def verdict(key: str, mean: float, half: float) -> str:
    """'better' / 'worse' when the 95 % CI of a paired difference excludes 0, else 'no significant difference'."""
    if mean - half > 0:
        return "better" if HIGHER_IS_BETTER[key] else "worse"
    if mean + half < 0:
        return "worse" if HIGHER_IS_BETTER[key] else "better"
    return "no significant difference"


def validation(setup: TuneSetup, results, tuned_is_default: bool) -> dict:
    """Paired differences (95 % CI, verdict) on the held-out split: tuned - without STEAM, tuned -
    default and default - without STEAM."""
    from steam_jax.evaluation import paired_differences

    base, default, tuned = aliases(setup)
    by = {a: [r for r in results if r["algorithm"] == a] for a in (base, default, tuned)}
    if tuned_is_default:
        by[tuned] = by[default]
    keys = table_keys(setup.env)
    out = {"keys": list(keys), "tuned_is_default": tuned_is_default}
    for name, (a, b) in {"tuned_vs_no_steam": (tuned, base), "tuned_vs_default": (tuned, default),
                         "default_vs_no_steam": (default, base)}.items():
        d = paired_differences(by[a], by[b], keys)
        out[name] = {"pairs": d["n"], **{k: {"mean": d[k][0], "ci95": d[k][1], "verdict": verdict(k, *d[k])}
                                         for k in keys}}
    return out


def run(setup: TuneSetup, *, progress: bool = True, devices=None) -> dict:
    """Tune (one ``evaluate`` of the tuning plan), choose by ``RULE``, validate on the held-out split;
    -> ``document``. Both plans are checked (maps, tasks, every arm built) before anything is compiled."""
    from steam_jax import evaluation, report

    setup = check(setup)
    tuning_specs, held_specs = split_specs(setup)
    tuning = evaluation.prepare(tuning_plan(setup, tuning_specs))
    held = evaluation.prepare(held_out_plan(setup, held_specs, setup.default))  # its tasks, before any compute
    tuning_records = evaluation.evaluate(tuning, progress=progress, devices=devices)
    rows = tuning_table(setup, tuning_records)
    pick = choose(rows)
    tuned = candidate_config(setup.default, rows[pick]["modules"], rows[pick]["setting"])
    if tuned != setup.default:
        held = evaluation.prepare(held_out_plan(setup, held_specs, tuned), tasks=held.tasks)
    held_records = evaluation.evaluate(held, progress=progress, devices=devices)
    return document(setup, tuned, rows, pick, validation(setup, held_records, tuned == setup.default),
                    {"tuning": tuning.record, "held_out": held.record},
                    {"tuning": len(tuning_specs), "held_out": len(held_specs)},
                    report.steam_warnings(tuning_records) + report.steam_warnings(held_records))


def config_fields(cfg) -> dict:
    """Every ``SteamConfig`` field of ``cfg``, by name."""
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}


def document(setup: TuneSetup, tuned, rows, pick: int, checked: dict, plans: dict, episodes: dict,
             warnings: Sequence[str] = ()) -> dict:
    """The tuned setting and everything that produced it, in JSON form (see the module docstring)."""
    from steam_jax.resumable import jsonable

    policy = {k: v for k, v in plans["held_out"]["arms"][0].items() if k not in ("steam", "sweep")}
    splits = {}
    for name, split in (("tuning", setup.tuning), ("held_out", setup.held_out)):
        splits[name] = {"map_seeds": [split.seeds.start, split.seeds.stop - 1], "maps": split.count,
                        "episodes": episodes[name]}
    splits["tuning"]["candidates"] = len(rows)
    return {
        "format": FORMAT,
        "steam_config": config_fields(tuned),
        "tuned_for": {"policy": policy, "env": jsonable(setup.env), "family": dict(setup.family),
                      "agents": list(setup.agents), "task_seeds": list(setup.task_seeds)},
        "splits": splits,
        "rule": RULE,
        "grid": {"modules": ["+".join(m) for m in setup.modules], "params": {k: list(v) for k, v in setup.grid.items()}},
        "default": {"steam_config": config_fields(setup.default), "row": next(i for i, r in enumerate(rows) if r["default"])},
        "tuning": list(rows),
        "chosen": {"row": pick, "modules": rows[pick]["modules"], "setting": rows[pick]["setting"],
                   "is_default": rows[pick]["default"]},
        "validation": checked,
        "warnings": list(warnings),
        "plans": plans,
    }


def write(path, doc: dict) -> None:
    """``doc`` to ``path`` atomically (complete or absent)."""
    from steam_jax._io import atomic_write_json

    atomic_write_json(path, doc)


def config_from_fields(fields: dict, what: str):
    """A ``SteamConfig`` from exactly its fields (ValueError naming unknown and missing ones, or the
    field ``SteamConfig`` refuses)."""
    from steam_jax.steam import SteamConfig

    if not isinstance(fields, dict):
        raise ValueError(f"{what}: steam_config must be a mapping of SteamConfig fields, got {type(fields).__name__}")
    names = [f.name for f in dataclasses.fields(SteamConfig)]
    unknown, missing = sorted(set(fields) - set(names)), [n for n in names if n not in fields]
    if unknown or missing:
        raise ValueError(f"{what}: its steam_config fields do not match SteamConfig's"
                         + (f"; unknown: {unknown}" if unknown else "") + (f"; missing: {missing}" if missing else ""))
    try:
        return SteamConfig(**fields)
    except ValueError as e:
        raise ValueError(f"{what}: {e}") from None


def load_steam_config(path):
    """The ``SteamConfig`` of a file ``write`` made (ValueError naming the file and the problem)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"STEAM config file {path} does not exist")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"STEAM config file {path} is not readable JSON ({e})") from None
    tag = data.get("format") if isinstance(data, dict) else None
    if tag != FORMAT:
        raise ValueError(f"{path} is not a STEAM config file (format {tag!r}, expected {FORMAT!r}; "
                         "'steam-jax tune --out FILE' writes one)")
    return config_from_fields(data.get("steam_config"), str(path))


def table_text(doc: dict) -> str:
    """The tuning table and the held-out validation of ``doc`` as markdown, for the terminal."""
    from steam_jax import report

    keys = doc["validation"]["keys"]
    marks = lambda i, r: ("chosen" if i == doc["chosen"]["row"] else "") + (" default" if r["default"] else "")  # noqa: E731
    head = ["modules", "setting", "episodes", *keys, ""]
    body = [["+".join(r["modules"]), ",".join(f"{k}={v:g}" for k, v in r["setting"].items()), r["episodes"],
             *(report.format_value(k, r[k]) for k in keys), marks(i, r).strip()] for i, r in enumerate(doc["tuning"])]
    val = doc["validation"]
    vrows = []
    for name, label in (("tuned_vs_no_steam", "tuned - no STEAM"), ("tuned_vs_default", "tuned - default"),
                        ("default_vs_no_steam", "default - no STEAM")):
        v = val[name]
        vrows.append([label, v["pairs"], *(f"{report.format_diff((v[k]['mean'], v[k]['ci95']))} ({v[k]['verdict']})"
                                          for k in keys)])
    sp = doc["splits"]
    return "\n".join([
        f"tuning split: {sp['tuning']['maps']} maps (seeds {sp['tuning']['map_seeds'][0]}..{sp['tuning']['map_seeds'][1]}), "
        f"{sp['tuning']['episodes']} episodes x {sp['tuning']['candidates']} candidates; mean ± 95% CI",
        report.markdown_table(head, body),
        f"rule: {doc['rule']}",
        "",
        f"held-out split: {sp['held_out']['maps']} maps (seeds {sp['held_out']['map_seeds'][0]}.."
        f"{sp['held_out']['map_seeds'][1]}), {sp['held_out']['episodes']} episodes; paired differences, 95% CI",
        report.markdown_table(["comparison", "pairs", *keys], vrows),
        *doc["warnings"],
    ])
