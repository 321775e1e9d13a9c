"""What does a re-routed agent's corrected cost-to-go look like to a policy that reads it? (studies/steam_fidelity.md)

Replays greedy+STEAM episodes (the states an evaluation actually visits), recomputes the
congestion-aware update at every update step for both forms of the corrected field
(``SteamConfig.corrected_field`` 'enter' and 'exit') and, for every re-routed agent, reports:

* ``v in window``: a penalised cell lies in the agent's 11x11 window (MAPF-GPT's cost-to-go tokens);
* ``v adjacent``: a penalised cell is one move away;
* ``pulled into v``: the steepest-descent successor of the corrected field (what a field-following
  policy takes: the greedy policy, MAPF-GPT's "greedy" token bits) is a penalised cell;
* ``v downhill bit``: the neighbour bit of MAPF-GPT's greedy token is set for a penalised cell;
* ``clamped tokens``: share of the window's cost-to-go tokens beyond +-20 (tokens 42/43), corrected
  vs static field.

    python experiments/studies/steam_field_check.py --cell bmaze-48 --episodes 16
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from steam_ablation import cell_specs  # noqa: E402

from steam_jax import cost2go, env, runner  # noqa: E402
from steam_jax.evaluation import stack_tasks, task_for_spec  # noqa: E402
from steam_jax.policies.greedy import make_greedy_policy  # noqa: E402
from steam_jax.policies.mapf_gpt import tokenizer  # noqa: E402
from steam_jax.steam import FIXED_BUFFERS, SteamConfig, congestion_update, make_params, wrap  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cell", default="bmaze-48")
    ap.add_argument("--episodes", type=int, default=16)
    args = ap.parse_args(argv)
    env_cfg = env.EnvConfig(collision_system="soft", on_target="nothing", max_episode_steps=128)
    specs = cell_specs(args.cell, args.episodes)
    tlist = [task_for_spec(s, env_cfg) for s in specs]
    tasks = stack_tasks(tlist)
    base = SteamConfig.paper(**FIXED_BUFFERS, horizon=16, corrected_field="enter")
    pol = wrap(make_greedy_policy(beta=2.0), base)
    keys = jax.random.split(jax.random.PRNGKey(0), len(specs))
    out = jax.jit(partial(runner.batch_rollout, env_cfg, pol, record=True, action_mode="argmax"))(pol.params, tasks, keys)
    pos_all = np.asarray(out.positions)
    print(f"# steam_field_check {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} cell={args.cell} "
          f"episodes={len(specs)} (states from greedy+STEAM, H=16)")
    print("| corrected field | re-routed agent-updates | v in window | v adjacent | pulled into v | v downhill bit "
          "| clamped tokens (corrected / static) |")
    print("|---|---|---|---|---|---|---|")
    for form in ("enter", "exit"):
        cfg = dataclasses.replace(base, corrected_field=form, temporal=False)
        upd = jax.jit(lambda o, c=cfg: congestion_update(c, make_params(c), o))
        tok = jax.jit(tokenizer.cost2go_window_tokens)
        gtok = jax.jit(tokenizer.greedy_tokens)
        nxt = jax.jit(cost2go.next_cells)
        stats = np.zeros(5)
        clamp_c = clamp_s = cells = 0
        for e, t in enumerate(tlist):
            fields = cost2go.distance_fields(t.obstacles, t.goals[:, 0])
            for step in range(0, env_cfg.max_episode_steps, cfg.update_interval):
                p = jnp.asarray(pos_all[e, step])
                st = env.reset(env_cfg, t).replace(positions=p, step=jnp.int32(step))
                o = runner.observation(st, fields, jnp.zeros((p.shape[0],), jnp.int32))
                u = upd(o)
                rr = np.asarray(u["rerouted"])
                if not rr.any():
                    continue
                pen = np.asarray(u["penalties"]) > 0  # (N, H, W)
                f = u["fields"]
                pp = np.asarray(p)
                hh, ww = pen.shape[1:]
                rows = np.clip(pp[:, 0, None, None] + np.arange(-5, 6)[None, :, None], 0, hh - 1)
                cols = np.clip(pp[:, 1, None, None] + np.arange(-5, 6)[None, None, :], 0, ww - 1)
                inside = ((pp[:, 0, None, None] + np.arange(-5, 6)[None, :, None]) == rows) & \
                         ((pp[:, 1, None, None] + np.arange(-5, 6)[None, None, :]) == cols)
                win_pen = pen[np.arange(len(pp))[:, None, None], rows, cols] & inside
                nc = np.asarray(nxt(t.obstacles, p))  # (N, 5, 2)
                vals = np.asarray(cost2go.field_at(f, jnp.asarray(nc)))  # (N, 5)
                best = np.argmin(np.where(np.isfinite(vals), vals, np.inf), axis=1)
                pen_next = pen[np.arange(len(pp))[:, None], nc[..., 0], nc[..., 1]]  # (N, 5)
                adj = pen_next[:, 1:].any(axis=1)
                pulled = pen_next[np.arange(len(pp)), best] & (best != 0)
                bits = (np.asarray(gtok(t.obstacles, p, f)) - tokenizer.TOK_GREEDY0)
                bit_arr = np.stack([(bits >> 3) & 1, (bits >> 2) & 1, (bits >> 1) & 1, bits & 1], 1).astype(bool)
                downhill_v = (bit_arr & pen_next[:, 1:]).any(axis=1)
                stats += [rr.sum(), (win_pen.any(axis=(1, 2)) & rr).sum(), (adj & rr).sum(),
                          (pulled & rr).sum(), (downhill_v & rr).sum()]
                tc = np.asarray(tok(t.obstacles, p, f))[rr]
                ts = np.asarray(tok(t.obstacles, p, fields))[rr]
                big = (tokenizer.TOK_ABOVE, tokenizer.TOK_BELOW)
                clamp_c += np.isin(tc, big).sum()
                clamp_s += np.isin(ts, big).sum()
                cells += tc.size
        n = max(stats[0], 1)
        print(f"| {form} | {int(stats[0])} | {stats[1] / n:.3f} | {stats[2] / n:.3f} | {stats[3] / n:.3f} | "
              f"{stats[4] / n:.3f} | {clamp_c / max(cells, 1):.4f} / {clamp_s / max(cells, 1):.4f} |", flush=True)


if __name__ == "__main__":
    main()
