"""STEAM hyper-parameter sweeps: the whole grid in one compiled function (vmap over traced params).

``make_param_grid`` turns value lists for ``alpha``, ``gamma_time``, ``gamma_dist`` (any traced
``SteamParams`` field) into a params pytree with a leading axis P (the Cartesian product) plus a label
per setting; an ``eval_plan.Arm(sweep=grid)`` (``steam-jax sweep``) or ``evaluation.evaluate_policy(...,
sweep_labels=labels)`` runs it as ``runner.sweep_rollout``.
``best_setting`` picks the winner (by default highest mean CSR, then ISR, then lowest SoC; ``steam_jax.tune``
passes its own rule) and ``plot_heatmaps`` draws success-rate and SoC heatmaps over two of the swept axes.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from steam_jax.evaluation import mean_ci


def grid_settings(grid: dict[str, Sequence[float]], fields: Sequence[str] | None = None):
    """The Cartesian product of ``grid`` (field -> values), checked: -> (labels, [{field: value}]),
    over the fields in sorted order, the order an ``eval_plan.Arm`` stores its sweep in, so a label
    made here is the one the arm's records carry. ``fields``: the names a grid may sweep (default:
    ``SteamParams``'s)."""
    if not grid:
        raise ValueError("a sweep needs at least one swept hyper-parameter")
    if fields is None:
        from steam_jax.steam import SteamParams

        fields = [f.name for f in dataclasses.fields(SteamParams)]
    names = sorted(grid)
    for n in names:
        if n not in fields:
            raise ValueError(f"unknown STEAM hyper-parameter {n!r} in the sweep grid")
        vals = list(grid[n])
        if not vals or any(not np.isfinite(v) or v < 0 for v in vals):
            raise ValueError(f"sweep values for {n} must be a non-empty list of finite numbers >= 0, got {vals}")
    settings = [dict(zip(names, combo)) for combo in itertools.product(*(list(grid[n]) for n in names))]
    labels = ["[" + ",".join(f"{k}={v:g}" for k, v in s.items()) + "]" for s in settings]
    return labels, settings


def make_param_grid(params: dict, grid: dict[str, Sequence[float]]):
    """params: a wrapped policy's params ``{'inner', 'steam'}``; grid: field -> values.

    Returns (stacked params with leading axis P, list of labels, list of {field: value}).
    """
    steam_p = params["steam"]
    labels, settings = grid_settings(grid, [f.name for f in dataclasses.fields(steam_p)])
    per = [
        {"inner": params["inner"], "steam": steam_p.replace(**{k: jnp.float32(v) for k, v in s.items()})}
        for s in settings
    ]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *per)
    return stacked, labels, settings


SUMMARY_KEYS = ("CSR", "ISR", "SoC", "makespan")


def summarize_settings(results, labels, settings, algorithm: str, keys=SUMMARY_KEYS):
    """Per setting (the records of ``algorithm + label``): mean ± CI of each of ``keys`` over its
    episodes; (nan, nan) for a metric the records do not have (SoC and makespan under 'finish')."""
    rows = []
    for label, s in zip(labels, settings):
        recs = [r for r in results if r["algorithm"] == algorithm + label]
        row = {"setting": s, "label": label, "episodes": len(recs)}
        for k in keys:
            vals = [r["metrics"][k] for r in recs if k in r["metrics"]]
            row[k] = mean_ci(vals) if vals else (float("nan"), float("nan"))
        rows.append(row)
    return rows


def best_setting(rows, key=None):
    """The first row with the largest ``key(row)`` (default: mean CSR, then ISR, then lowest SoC), so
    exact ties go to the earlier row in grid order."""
    if key is None:
        key = lambda r: (r["CSR"][0], r["ISR"][0], -r["SoC"][0])  # noqa: E731
    return max(rows, key=key)


def plot_heatmaps(rows, x: str, y: str, path: str, title: str = "") -> None:
    """Heatmaps of CSR, ISR and SoC over swept axes x, y (other swept axes: their best value)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs = sorted({r["setting"][x] for r in rows})
    ys = sorted({r["setting"][y] for r in rows})
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, metric, cmap in zip(axes, ("CSR", "ISR", "SoC"), ("viridis", "viridis", "viridis_r")):
        grid = np.full((len(ys), len(xs)), np.nan)
        for r in rows:
            i, j = ys.index(r["setting"][y]), xs.index(r["setting"][x])
            v = r[metric][0]
            better = np.isnan(grid[i, j]) or (v > grid[i, j] if metric != "SoC" else v < grid[i, j])
            if better:
                grid[i, j] = v
        im = ax.imshow(grid, origin="lower", cmap=cmap, aspect="auto")
        ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
        ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
        ax.set_xlabel(x)
        ax.set_ylabel(y)
        ax.set_title(metric)
        for i in range(len(ys)):
            for j in range(len(xs)):
                ax.text(j, i, f"{grid[i, j]:.3g}", ha="center", va="center", color="k", fontsize=8,
                        bbox=dict(boxstyle="round,pad=0.15", fc="white", alpha=0.6, lw=0))
        fig.colorbar(im, ax=ax, shrink=0.8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
