"""pogema-toolbox interop: run steam_jax policies (with or without STEAM, shields) inside the toolbox.

Optional extra (``pip install -e ".[toolbox]"``); the core never imports this module.

``register()`` registers the algorithm ``steam-jax`` (config class ``SteamJaxConfig``), the
``Environment`` env (pogema_v0 -> ProvideGlobalObstacles -> MultiMapWrapper, the toolbox default) and
the regenerated benchmark maps, so a toolbox YAML can say::

    algorithms:
      greedy-STEAM:
        name: steam-jax
        policy: greedy
        steam: true
        max_episode_steps: 128        # the environment's (STEAM bounds its horizon by it)
        parallel_backend: sequential

The adapter reads pogema's MAPF observation (``global_obstacles``, ``global_xy``,
``global_target_xy``), crops the ``obs_radius`` padding back to map coordinates, and steps the same
jitted policy code as ``steam_jax.runner`` with the same per-step key schedule, so a deterministic
policy gives identical episodes both ways (tests/test_toolbox.py checks this).
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from steam_jax import cost2go, runner
from steam_jax.types import Observation


class SteamJaxAlgorithm:
    """A toolbox algorithm (``act(observations) -> actions``, ``reset_states()``)."""

    def __init__(self, cfg):
        from steam_jax.env import EnvConfig
        from steam_jax.eval_plan import Arm
        from steam_jax.evaluation import build_arm

        steam_cfg = None
        if cfg.steam:
            from steam_jax.steam import SteamConfig

            steam_cfg = SteamConfig(
                alpha=cfg.steam_alpha,
                gamma_time=cfg.steam_gamma_time,
                gamma_dist=cfg.steam_gamma_dist,
                update_interval=cfg.steam_interval,
            )
        self.cfg = cfg
        # action_mode None (the default): the policy's own default (MAPF-GPT samples, greedy argmax)
        arm = build_arm(Arm(cfg.policy, cfg.policy, checkpoint=cfg.checkpoint, steam=steam_cfg, shield=cfg.shield,
                            stall_escape=cfg.stall_escape, action_mode=cfg.action_mode, temperature=cfg.temperature),
                        EnvConfig(cfg.collision_system, cfg.on_target, cfg.max_episode_steps, cfg.obs_radius))
        self.policy, self.filters, self.action_mode = arm.policy, arm.filters, arm.action_mode
        self._fparams = tuple(f.params for f in self.filters)
        self._init = jax.jit(lambda p, obs, k: runner.init_states(self.policy, p, self.filters, self._fparams, obs, k))
        self._step = jax.jit(self._step_fn)
        self.reset_states()

    def _step_fn(self, params, pstate, fstates, obs, key):
        return runner.decide(self.policy, params, pstate, self.filters, self._fparams, fstates, obs, key,
                             self.action_mode, self.cfg.temperature)  # runner.rollout's step and key schedule

    def reset_states(self):
        self._pstate = None
        self._fstates = None
        self._fields = None
        self._goals = None
        self._last = None
        self._t = 0
        self._key = None

    def act(self, observations):
        r = self.cfg.obs_radius
        g = np.asarray(observations[0]["global_obstacles"], bool)
        obstacles = jnp.asarray(g[r:-r, r:-r])
        pos = jnp.asarray([o["global_xy"] for o in observations], jnp.int32) - r
        goals = jnp.asarray([o["global_target_xy"] for o in observations], jnp.int32) - r
        n = pos.shape[0]
        if self._fields is None:
            self._fields = cost2go.distance_fields_jit(obstacles, goals)
        elif not bool(jnp.all(goals == self._goals)):  # lifelong: new goals
            changed = jnp.any(goals != self._goals, axis=-1)
            new = cost2go.distance_fields_jit(obstacles, goals)
            self._fields = jnp.where(changed[:, None, None], new, self._fields)
        self._goals = goals
        # finish mode: pogema hides an agent once it reached its goal
        active = jnp.ones((n,), bool) if self.cfg.on_target != "finish" else ~jnp.all(pos == goals, axis=-1)
        if self._last is None:
            self._last = jnp.full((n,), -1, jnp.int32)
        obs = Observation(obstacles, pos, goals, self._fields, active, self._last, jnp.int32(self._t))
        if self._pstate is None:
            key, k_init = jax.random.split(jax.random.PRNGKey(self.cfg.seed or 0))
            self._key = key
            self._pstate, self._fstates = self._init(self.policy.params, obs, k_init)
        actions, self._pstate, self._fstates, self._key = self._step(
            self.policy.params, self._pstate, self._fstates, obs, self._key
        )
        self._last = actions
        self._t += 1
        return [int(a) for a in np.asarray(actions)]


def _config_class():
    from pogema_toolbox.algorithm_config import AlgoBase

    class SteamJaxConfig(AlgoBase):
        name: str = "steam-jax"
        policy: str = "greedy"
        checkpoint: Optional[str] = None
        steam: bool = False
        steam_alpha: float = 0.3
        steam_gamma_time: float = 4.0
        steam_gamma_dist: float = 4.0
        steam_interval: int = 5
        shield: Optional[str] = None
        stall_escape: int = 0
        action_mode: Optional[str] = None
        temperature: float = 1.0
        obs_radius: int = 5
        max_episode_steps: int = 128  # the environment's: STEAM's horizon 'full' is bounded by it
        on_target: str = "nothing"
        collision_system: str = "soft"
        parallel_backend: str = "sequential"
        device: str = "cpu"

    return SteamJaxConfig


def register(with_benchmark_maps: bool = True) -> None:
    """Register ``steam-jax`` (algorithm), ``Environment`` (env) and the benchmark maps in the toolbox."""
    from pogema_toolbox.create_env import Environment, create_env_base
    from pogema_toolbox.registry import ToolboxRegistry

    ToolboxRegistry.register_env("Environment", create_env_base, Environment)
    ToolboxRegistry.register_algorithm("steam-jax", SteamJaxAlgorithm, _config_class())
    if with_benchmark_maps:
        from steam_jax import maps

        for which in ("random", "mazes", "warehouse"):
            ToolboxRegistry.register_maps(maps.benchmark_maps(which))
