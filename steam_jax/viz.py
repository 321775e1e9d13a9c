"""Pictures of episodes (host side only; the core never imports this module).

* ``render_svg``: an animated SVG (SMIL, plays in any browser) of one episode: obstacles, goals, agents
  with fading trails, and optional per-step overlays (STEAM's predicted congestion points, penalised
  cells, re-routed / delayed agents).
* ``render_gif``: the same frames as a GIF (matplotlib + Pillow).
* ``plot_vs_agents``: success rate / makespan / SoC vs number of agents, one line per algorithm (the
  style of the STEAM paper's Fig. 3).
"""

from __future__ import annotations

import colorsys
from typing import Sequence

import numpy as np


def _colors(n: int) -> list[str]:
    out = []
    for i in range(n):
        r, g, b = colorsys.hls_to_rgb((i * 0.618033988749895) % 1.0, 0.5, 0.75)
        out.append(f"#{int(r * 255):02x}{int(g * 255):02x}{int(b * 255):02x}")
    return out


def render_svg(
    obstacles,
    positions,
    goals,
    *,
    cell: int = 16,
    seconds_per_step: float = 0.25,
    congestion: Sequence[Sequence[tuple[int, int]]] | None = None,
    penalised: Sequence[Sequence[tuple[int, int]]] | None = None,
    rerouted: np.ndarray | None = None,
    delayed: np.ndarray | None = None,
    title: str = "",
) -> str:
    """Animated SVG of one episode.

    Args:
      obstacles: (H, W) bool.
      positions: (T + 1, N, 2) int (row, col) per step.
      goals: (N, 2) int, or (T + 1, N, 2) for lifelong runs.
      cell: pixel size of a cell.
      congestion: per step, the predicted congestion cells (drawn as red crosses).
      penalised: per step, cells with a STEAM spatial penalty (orange squares).
      rerouted / delayed: (T + 1, N) bool; re-routed agents get a blue ring, delayed agents an orange ring.
    Returns:
      SVG text. A legend under the map names every mark drawn. Each animated attribute's static value is
      its step-0 value, so a viewer without SMIL (an image preview, a PDF) shows the first frame,
      overlays included.
    """
    obstacles = np.asarray(obstacles, bool)
    positions = np.asarray(positions)
    t1, n, _ = positions.shape
    goals = np.asarray(goals)
    if goals.ndim == 2:
        goals = np.broadcast_to(goals, (t1, n, 2))
    h, w = obstacles.shape
    dur = max(t1, 1) * seconds_per_step
    cols = _colors(n)
    top = 18 if title else 0
    steam = any(x is not None for x in (congestion, penalised, rerouted, delayed))
    legend = _legend(steam)
    width = max(w * cell, int(len(title) * 6.6) + 8, _LEGEND_COL * 2)  # room for the title and legend
    height = h * cell + top + _LEGEND_ROW * ((len(legend) + 1) // 2) + 6
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
        f'viewBox="0 0 {width} {height}">',
        '<rect width="100%" height="100%" fill="#ffffff"/>',
    ]
    if title:
        out.append(f'<text x="4" y="13" font-family="sans-serif" font-size="12">{title}</text>')
    out.append(f'<g id="episode" transform="translate(0,{top})">')
    for r, c in np.argwhere(obstacles):
        out.append(f'<rect x="{c * cell}" y="{r * cell}" width="{cell}" height="{cell}" fill="#3a3a3a"/>')
    key_times = ";".join(f"{k / max(t1 - 1, 1):.5f}" for k in range(t1))

    def discrete(attr, values):
        vals = ";".join(str(v) for v in values)
        return (
            f'<animate attributeName="{attr}" dur="{dur:.2f}s" repeatCount="indefinite" calcMode="discrete" '
            f'keyTimes="{key_times}" values="{vals}"/>'
        )

    def overlay(cells_per_step, draw):
        # One element per distinct cell, visible on the steps where it is listed.
        if cells_per_step is None:
            return
        where: dict[tuple[int, int], np.ndarray] = {}
        for t, cells in enumerate(cells_per_step[:t1]):
            for rc in cells:
                where.setdefault((int(rc[0]), int(rc[1])), np.zeros(t1, bool))[t] = True
        for (r, c), vis in where.items():
            out.append(draw(r, c, int(vis[0]), discrete("opacity", [1 if v else 0 for v in vis])))

    overlay(
        penalised,
        lambda r, c, op, anim: f'<rect x="{c * cell}" y="{r * cell}" width="{cell}" height="{cell}" '
        f'fill="{_PENALISED}" opacity="{op}" fill-opacity="0.35">{anim}</rect>',
    )
    # goals: small squares in the agent colour
    for i in range(n):
        gx = [int(goals[t, i, 1]) * cell + cell // 4 for t in range(t1)]
        gy = [int(goals[t, i, 0]) * cell + cell // 4 for t in range(t1)]
        anim = discrete("x", gx) + discrete("y", gy) if len(set(gx)) + len(set(gy)) > 2 else ""
        out.append(
            f'<rect x="{gx[0]}" y="{gy[0]}" width="{cell // 2}" height="{cell // 2}" fill="none" '
            f'stroke="{cols[i]}" stroke-width="2">{anim}</rect>'
        )
    overlay(
        congestion,
        lambda r, c, op, anim: f'<g opacity="{op}">{anim}{_cross(c * cell, r * cell, cell)}</g>',
    )
    rad = cell * 0.38
    for i in range(n):
        xs = [int(positions[t, i, 1]) * cell + cell / 2 for t in range(t1)]
        ys = [int(positions[t, i, 0]) * cell + cell / 2 for t in range(t1)]
        # trail: the last 4 cells visited, drawn as fading dots
        for lag, op in ((3, 0.12), (2, 0.2), (1, 0.3)):
            lx = [xs[max(t - lag, 0)] for t in range(t1)]
            ly = [ys[max(t - lag, 0)] for t in range(t1)]
            out.append(
                f'<circle cx="{lx[0]}" cy="{ly[0]}" r="{rad * 0.45:.1f}" fill="{cols[i]}" opacity="{op}">'
                f'{discrete("cx", lx)}{discrete("cy", ly)}</circle>'
            )
        ring, stroke = "", "none"
        if rerouted is not None or delayed is not None:
            rr = np.zeros(t1, bool) if rerouted is None else np.asarray(rerouted)[:t1, i]
            dd = np.zeros(t1, bool) if delayed is None else np.asarray(delayed)[:t1, i]
            strokes = [_DELAYED if d else (_REROUTED if r else "none") for r, d in zip(rr, dd)]
            ring, stroke = discrete("stroke", strokes), strokes[0]
        out.append(
            f'<circle cx="{xs[0]}" cy="{ys[0]}" r="{rad:.1f}" fill="{cols[i]}" stroke="{stroke}" stroke-width="2.5">'
            f'{discrete("cx", xs)}{discrete("cy", ys)}{ring}</circle>'
        )
    out.append("</g>")
    out.append(f'<g id="legend" transform="translate(0,{top + h * cell + 4})" font-family="sans-serif" font-size="11">')
    for k, (mark, label) in enumerate(legend):
        x, y = (k % 2) * _LEGEND_COL + 4, (k // 2) * _LEGEND_ROW
        out.append(f'<g transform="translate({x},{y})">{mark}<text x="18" y="11">{label}</text></g>')
    out.append("</g></svg>")
    return "\n".join(out)


_PENALISED, _REROUTED, _DELAYED = "#ff9900", "#0055ff", "#ff8800"
_LEGEND_ROW, _LEGEND_COL = 16, 240


def _cross(x, y, cell) -> str:
    return (f'<line x1="{x + 2}" y1="{y + 2}" x2="{x + cell - 2}" y2="{y + cell - 2}" stroke="#e00000" stroke-width="2"/>'
            f'<line x1="{x + cell - 2}" y1="{y + 2}" x2="{x + 2}" y2="{y + cell - 2}" stroke="#e00000" stroke-width="2"/>')


def _legend(steam: bool) -> list[tuple[str, str]]:
    """(mark in a 14-px box, label) for every kind of mark ``render_svg`` draws; STEAM's only when drawn."""
    # the agent mark is a rounded square, so the picture's circles are exactly its agents and trails
    items = [
        ('<rect x="2" y="2" width="11" height="11" rx="5.5" fill="#3c8dd9"/>', "agent (faded dots: its trail)"),
        ('<rect x="3" y="3" width="8" height="8" fill="none" stroke="#3c8dd9" stroke-width="2"/>',
         "goal (outline in the agent's colour)"),
        ('<rect x="1" y="1" width="12" height="12" fill="#3a3a3a"/>', "obstacle"),
    ]
    if steam:
        items += [
            (f'<g>{_cross(0, 0, 14)}</g>', "predicted congestion point"),
            (f'<rect x="1" y="1" width="12" height="12" fill="{_PENALISED}" fill-opacity="0.35"/>',
             "cell penalised for a re-routed agent"),
            (f'<rect x="2" y="2" width="11" height="11" rx="5.5" fill="#dddddd" stroke="{_REROUTED}" stroke-width="2.5"/>',
             "re-routed agent"),
            (f'<rect x="2" y="2" width="11" height="11" rx="5.5" fill="#dddddd" stroke="{_DELAYED}" stroke-width="2.5"/>',
             "delayed agent"),
        ]
    return items


def render_gif(obstacles, positions, goals, path: str, *, cell: int = 12, fps: int = 6, congestion=None) -> None:
    """Write the episode as a GIF (one frame per step)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation

    obstacles = np.asarray(obstacles, bool)
    positions = np.asarray(positions)
    goals = np.asarray(goals)
    t1, n, _ = positions.shape
    h, w = obstacles.shape
    cols = _colors(n)
    fig, ax = plt.subplots(figsize=(w * cell / 72, h * cell / 72), dpi=72)
    ax.imshow(obstacles, cmap="Greys", vmin=0, vmax=1.4, interpolation="nearest")
    g = goals if goals.ndim == 2 else goals[0]
    ax.scatter(g[:, 1], g[:, 0], marker="s", facecolors="none", edgecolors=cols, s=cell * 2)
    dots = ax.scatter(positions[0, :, 1], positions[0, :, 0], c=cols, s=cell * 4)
    cross = ax.scatter([], [], marker="x", c="red", s=cell * 3)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    fig.tight_layout(pad=0)

    def update(t):
        dots.set_offsets(positions[t][:, ::-1])
        if congestion is not None and len(congestion[t]):
            cross.set_offsets(np.asarray(congestion[t])[:, ::-1])
        else:
            cross.set_offsets(np.empty((0, 2)))
        return dots, cross

    anim = animation.FuncAnimation(fig, update, frames=t1, blit=True)
    # Render to a temporary name, then rename: a killed run never leaves a truncated GIF at ``path``.
    import os
    import tempfile

    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".gif", dir=d)
    os.close(fd)
    try:
        anim.save(tmp, writer=animation.PillowWriter(fps=fps))
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)


def plot_vs_agents(rows, path: str, metrics: Sequence[str] = ("CSR", "makespan", "SoC"), title: str = "") -> None:
    """Plot metric means (± 95% CI bands) vs num_agents per algorithm from ``evaluation.summarize`` rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    algos = sorted({r["algorithm"] for r in rows})
    fig, axes = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 3.2))
    axes = np.atleast_1d(axes)
    for ax, m in zip(axes, metrics):
        for a in algos:
            rs = sorted((r for r in rows if r["algorithm"] == a), key=lambda r: r["num_agents"])
            x = [r["num_agents"] for r in rs]
            mu = np.array([r[m][0] for r in rs])
            ci = np.array([r[m][1] for r in rs])
            style = "--" if "STEAM" not in a else "-"
            (line,) = ax.plot(x, mu, style, marker="o", label=a)
            ax.fill_between(x, mu - ci, mu + ci, color=line.get_color(), alpha=0.15)
        ax.set_xlabel("number of agents")
        ax.set_title(m)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def steam_trace(pstate):
    """A ``runner.rollout(trace=...)`` function for STEAM-wrapped policies (jittable).

    Returns per step: congestion cells (K, 2) + valid (K,), penalised cells (K, 2) + valid (K,),
    re-routed (N,) and delayed (N,) agents of the last congestion-aware update.
    """
    import jax.numpy as jnp

    d = pstate.diag
    pts = d.points
    k = jnp.arange(pts.agents.shape[0])
    r = jnp.where(pts.agents[:, 0] == d.point_agent, 0, 1)
    return {
        "congestion": pts.cells[:, 0],
        "congestion_valid": pts.valid,
        "penalised": pts.cells[k, r],
        "penalised_valid": pts.valid & d.point_spatial & (d.point_agent >= 0),
        "rerouted": d.rerouted,
        "delayed": d.delayed,
    }


def render_episode(
    env_config, policy, task, key, svg_path: str, *, gif_path: str | None = None, title: str = "",
    action_mode: str | None = None, temperature: float = 1.0, filters=(),
):
    """Run one episode with ``record=True`` and write an animated SVG (and optionally a GIF).

    With a STEAM-wrapped policy (state with ``diag``) the predicted congestion points, penalised cells
    and re-routed / delayed agents are drawn. ``action_mode=None``: the policy's default. ``filters``: action
    filters (e.g. the CS-PIBT shield), as in ``runner.rollout``. Returns the episode metrics.
    """
    import jax
    import jax.numpy as jnp

    from steam_jax import cost2go, env, runner

    state0 = env.reset(env_config, task)
    obs0 = runner.observation(
        state0, cost2go.distance_fields(state0.obstacles, state0.goals), jnp.full((task.starts.shape[0],), -1, jnp.int32)
    )
    # Only the structure matters: does this policy carry STEAM diagnostics?
    probe = jax.eval_shape(lambda p, o, k: policy.init(p, o, k), policy.params, obs0, key)
    has_diag = getattr(probe, "diag", None) is not None
    trace = steam_trace if has_diag else None
    out = jax.jit(lambda p, t, k: runner.rollout(
        env_config, policy, p, t, k, record=True, trace=trace, action_mode=action_mode, temperature=temperature,
        filters=tuple(filters),
    ))(
        policy.params, task, key
    )
    steps = int(out.metrics["steps"])
    pos = np.asarray(out.positions)[: steps + 1]
    h, w = (int(x) for x in np.asarray(task.map_shape))
    obst = np.asarray(task.obstacles)[:h, :w]
    goals = np.asarray(task.goals)[:, 0]
    kw = {}
    if has_diag:
        tr = jax.tree_util.tree_map(np.asarray, out.trace)
        # trace[t] is the state after choosing the actions of step t: show it on frame t
        def cells(name):
            per = [tr[name][t][tr[name + "_valid"][t]].tolist() for t in range(steps)]
            return per + [[]]
        kw = dict(
            congestion=cells("congestion"),
            penalised=cells("penalised"),
            rerouted=np.concatenate([tr["rerouted"][:steps], np.zeros((1, pos.shape[1]), bool)]),
            delayed=np.concatenate([tr["delayed"][:steps], np.zeros((1, pos.shape[1]), bool)]),
        )
    svg = render_svg(obst, pos, goals, title=title, **kw)
    from steam_jax._io import atomic_write_bytes

    atomic_write_bytes(svg_path, svg.encode())
    if gif_path:
        render_gif(obst, pos, goals, gif_path, congestion=kw.get("congestion"))
    return {k: float(v) for k, v in out.metrics.items()}
