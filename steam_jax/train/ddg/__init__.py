"""Active fine-tuning of MAPF-GPT on its own failures, in the spirit of MAPF-GPT-DDG (Andreychuk et
al., 2025): failure detection (``detect``), rollouts, held-out evaluation and expert labels
(``collect``), and the resumable rounds (``rounds``). See ``rounds`` and docs/training.md."""

from steam_jax.train.ddg.collect import (collect_failures, collect_round, evaluate_held_out, failure_samples,
                                         make_tasks, map_instances, policy_rollout_fn, run_episodes)
from steam_jax.train.ddg.detect import KINDS, detect_by_agents, detect_failures
from steam_jax.train.ddg.rounds import DDGConfig, run_ddg

__all__ = ["DDGConfig", "KINDS", "collect_failures", "collect_round", "detect_by_agents", "detect_failures",
           "evaluate_held_out", "failure_samples", "make_tasks", "map_instances", "policy_rollout_fn", "run_ddg",
           "run_episodes"]
