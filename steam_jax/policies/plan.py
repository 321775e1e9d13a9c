"""Plan-replay policies: a centralised planner (the LaCAM expert) as a Policy.

The plan is computed on the host per episode, before the jitted rollout: ``policy.episode_params
(task) -> params`` gives that episode's params ``{'actions': (T, N) int32}``, and the
evaluation harness vmaps them with the tasks. ``apply`` turns the planned action of the current step
into logits (a margin of ``PLAN_MARGIN`` over the other actions, so argmax replays the plan exactly);
after the plan ends agents wait.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from steam_jax.policies.base import Policy, stateless_init

PLAN_MARGIN = 100.0


def _apply(params, state, obs, key):
    del key
    actions = params["actions"]
    t = jnp.minimum(obs.step, actions.shape[0] - 1)
    a = jnp.where(obs.step < actions.shape[0], actions[t], 0)
    return PLAN_MARGIN * (jnp.arange(5)[None, :] == a[:, None]).astype(jnp.float32), state


def make_lacam_policy(max_episode_steps: int, *, time_limit: float = 60.0, refine_iters: int = 200, seed: int = 0) -> Policy:
    """LaCAM plans improved by ``refine_iters`` LNS iterations (an iteration cap, not a time budget,
    so the plan depends on the seed only), replayed step by step. A failed solve (no plan within
    ``time_limit`` s) makes every agent wait, so the episode counts as a failure, and is recorded in
    ``policy.episode_params.failures``. Planning time is host time and is not part of ``runtime``."""
    return Policy(
        init=stateless_init,
        apply=_apply,
        params={"actions": jnp.zeros((max_episode_steps, 1), jnp.int32)},
        name="lacam",
        episode_params=LacamPlanner(max_episode_steps, time_limit, refine_iters, seed),
    )


@dataclass(eq=False)
class LacamPlanner:
    """``planner(task) -> {'actions': (T, N) int32}``: the LaCAM plan of one episode (host side).

    ``failures`` collects the message of every failed solve (those episodes' agents wait)."""

    max_episode_steps: int
    time_limit: float
    refine_iters: int
    seed: int
    failures: list = field(default_factory=list)

    def __call__(self, task) -> dict:
        from steam_jax.experts import NoSolutionError, plan_to_actions, solve

        h, w = (int(x) for x in np.asarray(task.map_shape))
        obst = np.asarray(task.obstacles)[:h, :w]
        starts = np.asarray(task.starts)
        goals = np.asarray(task.goals)[:, 0]
        acts = np.zeros((self.max_episode_steps, starts.shape[0]), np.int32)
        try:
            sol = solve(obst, starts, goals, time_limit=self.time_limit, seed=self.seed, refine=self.refine_iters > 0,
                        refine_iters=self.refine_iters or None, portfolio=0)
            plan = plan_to_actions(sol.paths)
            k = min(len(plan), self.max_episode_steps)
            acts[:k] = plan[:k]
        except NoSolutionError as e:
            self.failures.append(str(e))
        return {"actions": jnp.asarray(acts)}
