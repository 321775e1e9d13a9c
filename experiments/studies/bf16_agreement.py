"""Does bf16 MAPF-GPT inference pick the same actions as float32? (studies/cpu_stack.md)

    python experiments/studies/bf16_agreement.py [--maps 4] [--agents 16] [--checkpoint PATH]

Runs a MAPF-GPT checkpoint (the package default unless ``--checkpoint``; float32, argmax actions, so the episodes are deterministic) on the
first ``--maps`` benchmark mazes (``validation-mazes-seed-000..``, pogema task seed 0, 128 steps).
At every step, on the very same tokens, it also runs each bf16 matmul form this stack can run
(``bf16-out``, ``f32-out``, see model.py) and counts, over the active agents, how often the bf16 argmax
equals the f32 argmax, and how often a sample drawn with the same key from both logits agrees.
Then it plays the episodes again with each bf16 form acting (argmax) and reports CSR / ISR / SoC
next to float32's. Everything is one jitted rollout per arm; keys are fixed (seed 0).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from steam_jax import env as env_lib
from steam_jax import evaluation, maps, runner
from steam_jax.policies import mapf_gpt
from steam_jax.policies.base import Policy
from steam_jax.policies.mapf_gpt import model as gpt
from steam_jax.policies.mapf_gpt.policy import push_history
from steam_jax.policies.mapf_gpt.tokenizer import NUM_HISTORY, _tokenize

FORMS = ("bf16-out", "f32-out")


def checking_policy(cfg, params, forms):
    """f32 MAPF-GPT that also counts bf16 agreement on its own tokens (state: history, counters)."""
    f32 = gpt.make_batched_forward(cfg, dtype="float32")
    bfs = [gpt.make_batched_forward(cfg, dtype="bfloat16", bf16_dot=f) for f in forms]
    k = len(forms)

    def init(params, obs, key):
        del params, key
        n = obs.positions.shape[0]
        return (jnp.full((n, NUM_HISTORY), -1, jnp.int32),
                {"active": jnp.zeros((), jnp.int32), "argmax": jnp.zeros((k,), jnp.int32),
                 "sample": jnp.zeros((k,), jnp.int32), "max_abs": jnp.zeros((k,), jnp.float32)})

    def apply(params, state, obs, key):
        hist, c = state
        hist = push_history(hist, obs.last_actions)
        tok = _tokenize(obs.obstacles, obs.positions, obs.goals, obs.fields, hist, obs.active, "inference")
        lf = f32(params, tok)[:, :5]
        act = obs.active
        am, sm, mx = [], [], []
        for fwd in bfs:
            lb = fwd(params, tok)[:, :5]
            am.append(jnp.sum((jnp.argmax(lb, -1) == jnp.argmax(lf, -1)) & act))
            sm.append(jnp.sum((jax.random.categorical(key, lb) == jax.random.categorical(key, lf)) & act))
            mx.append(jnp.max(jnp.where(act[:, None], jnp.abs(lb - lf), 0.0)))
        c = {"active": c["active"] + jnp.sum(act), "argmax": c["argmax"] + jnp.stack(am).astype(jnp.int32),
             "sample": c["sample"] + jnp.stack(sm).astype(jnp.int32), "max_abs": jnp.maximum(c["max_abs"], jnp.stack(mx))}
        return lf, (hist, c)

    return Policy(init=init, apply=apply, params=params, name="mapf-gpt-f32-check")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--maps", type=int, default=4)
    ap.add_argument("--agents", type=int, default=16)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--forms", nargs="+", default=list(FORMS), choices=FORMS)
    args = ap.parse_args(argv)
    if not 1 <= args.maps <= 128 or args.agents < 1:
        raise ValueError("--maps must be in 1..128 and --agents >= 1")
    cfg, params = mapf_gpt.load_checkpoint(args.checkpoint or mapf_gpt.default_checkpoint())
    params = jax.tree_util.tree_map(jnp.asarray, params)
    env_config = env_lib.EnvConfig(max_episode_steps=128)
    all_maps = maps.benchmark_maps("mazes")
    names = sorted(all_maps)[: args.maps]
    specs = evaluation.make_specs({n: all_maps[n] for n in names}, [args.agents], [0])
    tasks = evaluation.stack_tasks([evaluation.task_for_spec(s, env_config) for s in specs])
    keys = jax.random.split(jax.random.PRNGKey(0), len(specs))
    print(f"# jax {jax.__version__}; {cfg}; maps {names}; {args.agents} agents; auto bf16 form "
          f"{gpt.resolve_bf16_dot(None)}; {time.strftime('%Y-%m-%d %H:%M:%S %Z')}")

    pol = checking_policy(cfg, params, args.forms)
    run = jax.jit(lambda p, t, k: runner.batch_rollout(env_config, pol, p, t, k, action_mode="argmax"))
    t0 = time.time()
    out = run(params, tasks, keys)
    c = jax.tree_util.tree_map(np.asarray, out.policy_state[1])
    print(f"# checked rollout {time.time() - t0:.0f} s")
    n = int(c["active"].sum())
    print("\n| bf16 form | active agent-steps | argmax agrees | same-key sample agrees | max abs logit diff |")
    print("|---|---|---|---|---|")
    for i, f in enumerate(args.forms):
        print(f"| {f} | {n} | {c['argmax'][:, i].sum() / n:.4f} | {c['sample'][:, i].sum() / n:.4f} | "
              f"{c['max_abs'][:, i].max():.4f} |")

    print("\n| acting policy (argmax) | episodes | CSR | ISR | SoC | makespan |")
    print("|---|---|---|---|---|---|")
    arms = [("float32", {"dtype": "float32"})] + [(f"bfloat16 {f}", {"dtype": "bfloat16", "bf16_dot": f})
                                                  for f in args.forms]
    for label, kw in arms:
        if label == "float32":
            m = out.metrics
        else:
            p2 = mapf_gpt.make_mapf_gpt_policy(cfg, params, **{k: v for k, v in kw.items() if k == "dtype"})
            if "bf16_dot" in kw:  # the policy factory takes the stack default; pin the form under test
                fwd = gpt.make_batched_forward(cfg, dtype="bfloat16", bf16_dot=kw["bf16_dot"])

                def apply(params, hist, obs, key, fwd=fwd):
                    del key
                    hist = push_history(hist, obs.last_actions)
                    tok = _tokenize(obs.obstacles, obs.positions, obs.goals, obs.fields, hist, obs.active, "inference")
                    return fwd(params, tok)[:, :5], hist

                p2 = Policy(init=p2.init, apply=apply, params=params, name=label)
            m = jax.jit(lambda p, t, k, p2=p2: runner.batch_rollout(env_config, p2, p, t, k, action_mode="argmax"))(
                params, tasks, keys).metrics
        m = jax.tree_util.tree_map(np.asarray, m)
        print(f"| {label} | {len(specs)} | {m['CSR'].mean():.3f} | {m['ISR'].mean():.3f} | {m['SoC'].mean():.1f} | "
              f"{m['makespan'].mean():.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
