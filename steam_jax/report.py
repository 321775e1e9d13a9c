"""Markdown tables of evaluation results: mean ± 95 % CI cells, paired differences, whole tables.

The one place tables are rendered: ``evaluation.format_table`` (the CLI's tables) and every script
under ``experiments/`` format their cells and tables here. Values come as ``(mean, half-width)``
pairs (``evaluation.mean_ci``, ``evaluation.summarize`` rows); a paired difference is the
``evaluation.paired_differences`` of two arms over the episodes both played.
"""

from __future__ import annotations

from typing import Callable, Iterable, Sequence

# metrics printed with three decimals (rates); the rest (steps, costs, rewards) with one
RATE_KEYS = ("CSR", "ISR", "avg_throughput", "agent_density")
MISSING = "–"


def format_mean_ci(mc, digits: int = 3, sep: str = " ± ", signed: bool = False) -> str:
    """'0.750 ± 0.120' (``signed``: '+0.750 ± 0.120', for differences) of a ``(mean, half-width)``."""
    m, c = mc
    return f"{m:{'+' if signed else ''}.{digits}f}{sep}{c:.{digits}f}"


def format_diff(mc, digits: int = 3, sep: str = " ± ") -> str:
    """A paired difference: '+0.250 ± 0.098'."""
    return format_mean_ci(mc, digits, sep, signed=True)


def format_value(key: str, mc) -> str:
    """A summary cell of metric ``key``: rates with three decimals, ``runtime_per_step`` in ms, the
    rest with one decimal; no spaces around ±, as in the CLI's tables."""
    m, c = mc
    if key == "runtime_per_step":
        m, c = m * 1e3, c * 1e3
    return format_mean_ci((m, c), 3 if key in RATE_KEYS or key == "runtime_per_step" else 1, "±")


def markdown_table(head: Sequence[str], rows: Iterable[Sequence]) -> str:
    """A markdown table; cells are converted with ``str``."""
    lines = ["| " + " | ".join(map(str, head)) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    return "\n".join(lines)


def summary_table(rows, keys: Sequence[str], by: Sequence[str] = ("num_agents",)) -> str:
    """The table of ``evaluation.summarize`` rows: algorithm, the ``by`` fields, episodes, one
    ``format_value`` column per key (runtime_per_step in ms); below it one ``steam_warnings`` line per
    arm whose STEAM dropped anything."""
    head = ["algorithm", *by, "episodes"] + [k + (" (ms)" if k == "runtime_per_step" else "") for k in keys]
    table = markdown_table(head, ([r["algorithm"], *[r[b] for b in by], r["episodes"]] + [format_value(k, r[k]) for k in keys]
                                  for r in rows))
    warnings = _steam_warning_lines((r["algorithm"], r.get("num_agents"), r["episodes"], r["steam_counters"])
                                    for r in rows if "steam_counters" in r)
    return "\n".join([table, *warnings])


def steam_warnings(records) -> list[str]:
    """One warning line per algorithm whose evaluation records show STEAM dropping work: congestion
    points beyond the ``max_points`` buffer, pairs never formed (``pair_group``), re-routes beyond
    ``max_rerouted`` or delays beyond ``max_delayed`` (the ``steam.COUNTERS`` of the records' metrics,
    summed over the arm's episodes). ``[]`` when nothing was dropped or no record has the counters
    (arms without STEAM). Every table of evaluation records prints them below itself."""
    return _steam_warning_lines((r["algorithm"], r["env_grid_search"].get("num_agents"), 1, r["metrics"])
                                for r in records if "steam_points_found" in r["metrics"])


def steam_counter_sums(records) -> dict[str, int]:
    """The ``steam.COUNTERS`` summed over ``records``: the drop counters (every record must carry
    them), and each of the others that every record carries (older files lack the newer ones)."""
    from steam_jax.steam.wrapper import COUNTERS, DROP_COUNTERS

    return {k: int(sum(r["metrics"][k] for r in records)) for k in COUNTERS
            if k in DROP_COUNTERS or all(k in r["metrics"] for r in records)}


def _steam_drops(c) -> list[str]:
    """What summed STEAM counters ``c`` say was dropped, in words (empty: nothing)."""
    unformed = int(c["steam_pairs_unformed"])
    cut = int(c["steam_points_found"]) - int(c["steam_points_kept"]) - unformed
    out = []
    if cut:
        out.append(f"{cut} of {int(c['steam_points_found'])} congestion points (the K buffer was full: raise max_points)")
    if unformed:
        out.append(f"{unformed} pairs never formed (more than pair_group agents on one cell: raise pair_group)")
    if c["steam_reroutes_dropped"]:
        out.append(f"{int(c['steam_reroutes_dropped'])} re-routes (raise max_rerouted)")
    if c["steam_delays_dropped"]:
        out.append(f"{int(c['steam_delays_dropped'])} delays (raise max_delayed)")
    return out


def _steam_warning_lines(items) -> list[str]:
    """``items``: (algorithm, agents or None, episodes, counters) per record or summary row."""
    from steam_jax.steam.wrapper import DROP_COUNTERS

    arms: dict[str, dict] = {}
    for alg, agents, episodes, c in items:
        a = arms.setdefault(alg, {"episodes": 0, "agents": set(), **{k: 0 for k in DROP_COUNTERS}})
        a["episodes"] += episodes
        for k in DROP_COUNTERS:
            a[k] += int(c[k])
        if agents is not None and _steam_drops(c):
            a["agents"].add(agents)
    lines = []
    for alg, a in arms.items():
        parts = _steam_drops(a)
        if parts:
            at = f"; at {', '.join(map(str, sorted(a['agents'])))} agents" if a["agents"] else ""
            lines.append(f"WARNING: STEAM dropped {', '.join(parts)} in {alg} ({a['episodes']} episodes{at}); its "
                         "corrections there were cut short by its fixed buffers (SteamConfig)")
    return lines


def paired_table(label_head: Sequence[str], rows: Iterable, pairs: Sequence[str], keys: Sequence[str], *,
                 header: Callable[[str, str], str] = lambda pair, key: f"{pair} {key}",
                 count_head: str = "pairs", fmt: Callable[[str, tuple], str] = lambda key, mc: format_diff(mc)) -> str:
    """Paired differences, one column per (pair, key).

    Args:
      label_head: the heads of the label columns (e.g. ``["agents"]``).
      rows: ``(labels, sides)`` per row: the label cells, and per pair of ``pairs`` an
        ``(arm_records, reference_records)`` couple, paired by ``evaluation.paired_differences``
        (episodes matched by map, agents and seed). A row where no pair shares an episode is left out.
      pairs: the pairs' names, for ``header(pair, key)``.
      count_head: head of the column of pair counts (one count per pair, '/'-joined).
      fmt: ``fmt(key, (mean, half-width))`` of a difference cell.
    """
    from steam_jax.evaluation import paired_differences

    out = []
    for labels, sides in rows:
        if len(sides) != len(pairs):
            raise ValueError(f"row {list(labels)}: {len(sides)} sides for {len(pairs)} pairs {list(pairs)}")
        ds = [paired_differences(a, r, keys) if a and r else None for a, r in sides]
        if not any(ds):
            continue
        counts = "/".join(str(d["n"]) if d else MISSING for d in ds)
        out.append([*labels, counts] + [fmt(k, d[k]) if d else MISSING for d in ds for k in keys])
    head = [*label_head, count_head] + [header(p, k) for p in pairs for k in keys]
    return markdown_table(head, out)
