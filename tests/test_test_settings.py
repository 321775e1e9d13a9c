"""The suite's compiler settings (conftest.py: TEST_XLA_FLAGS, a shared compilation cache) change how
fast programs compile, never what they compute: the same script, run under them and under XLA's
defaults, gives bit-identical trajectories, records and logits."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest
from conftest import SUITE_SETTINGS, TEST_XLA_FLAGS

# Digests of raw bytes, so one ulp of difference fails (XLA at O0 does fail this: 1 ulp in MAPF-GPT's
# logits). Covered: a sampled greedy + STEAM rollout (env, BFS and Bellman fields, STEAM's update and
# corrections, sampler) and the first-step logits of MAPF-GPT in float32 and bfloat16 and of PRIMAL2
# (convolutions, LSTM): the float paths of every network the package runs. The shield is integer logic
# (its own tests pin it).
SCRIPT = textwrap.dedent(
    """
    import hashlib, json, os, sys
    import jax, jax.numpy as jnp, numpy as np
    from steam_jax import cost2go, env, maps, runner, steam, tasks
    from steam_jax.policies import registry

    digest = lambda x: hashlib.sha256(np.ascontiguousarray(np.asarray(x)).tobytes()).hexdigest()
    cfg = env.EnvConfig(obs_radius=5, max_episode_steps=24)
    grid = maps.parse_map(maps.random_map(3, 10, 10, 0.25)).obstacles
    task = tasks.batch_tasks([tasks.sample_task(jax.random.PRNGKey(s), grid, 6) for s in range(2)])
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    greedy = steam.wrap(registry.make_policy("greedy"), steam.SteamConfig(episode_steps=cfg.max_episode_steps))
    out = jax.jit(lambda t, k: runner.batch_rollout(cfg, greedy, greedy.params, t, k, action_mode="sample",
                                                    record=True))(task, keys)

    def first_logits(policy):
        def f(t, k):
            s = env.reset(cfg, t)
            obs = runner.observation(s, cost2go.distance_fields(s.obstacles, s.goals), jnp.full(s.positions.shape[:1], -1))
            return policy.apply(policy.params, policy.init(policy.params, obs, k), obs, k)[0]
        return digest(jax.jit(jax.vmap(f))(task, keys))

    gpt = lambda dtype: registry.make_policy("mapf-gpt", checkpoint=sys.argv[1], dtype=dtype)
    print(json.dumps({"xla_flags": os.environ.get("XLA_FLAGS", ""),
                      "positions": digest(out.positions), "actions": digest(out.actions),
                      "metrics": {k: digest(v) for k, v in sorted(out.metrics.items()) if not k.startswith("runtime")},
                      "moves": float(np.asarray(out.metrics["moves"]).sum()),
                      "steam_points": int(np.asarray(out.policy_state.diag.total_points).sum()),
                      "mapf_gpt_float32": first_logits(gpt("float32")),
                      "mapf_gpt_bfloat16": first_logits(gpt("bfloat16")),
                      "primal2": first_logits(registry.make_policy("primal2"))}))
    """
)


def _run(ckpt, env):
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(ckpt)], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # two fresh processes, one compiling at XLA's defaults: run it when the flags or the stack change
@pytest.mark.skipif(not SUITE_SETTINGS, reason="STEAM_JAX_TEST_DEFAULT_XLA=1: the suite runs at default flags")
def test_suite_compiler_settings_compute_what_default_flags_compute(tiny_checkpoint):
    assert TEST_XLA_FLAGS in os.environ["XLA_FLAGS"] and os.environ.get("JAX_COMPILATION_CACHE_DIR")
    default = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    suite, plain = _run(tiny_checkpoint, dict(os.environ)), _run(tiny_checkpoint, default)
    assert TEST_XLA_FLAGS in suite.pop("xla_flags") and plain.pop("xla_flags") == ""
    assert suite["moves"] > 0 and suite["steam_points"] > 0  # the episodes ran and STEAM acted in them
    assert suite == plain
