"""Shared pytree types.

Conventions used everywhere in steam_jax (see docs/DESIGN.md):

* A grid is ``obstacles: (H, W) bool``; ``True`` is an obstacle.  Maps of different sizes are batched
  by padding on the bottom/right with obstacles (``maps.pad_obstacles``); coordinates never shift.
* Positions and goals are ``(N, 2) int32`` (row, col) in *unpadded* map coordinates.
* Actions are POGEMA's: 0 wait, 1 up, 2 down, 3 left, 4 right (``MOVES``).
* Cost-to-go fields are ``(N, H, W) float32``: cost from a cell to the agent's goal; obstacle and
  unreachable cells hold ``cost2go.UNREACHABLE`` (``+inf``).
* Every function here describes ONE episode; batches of episodes are made with ``jax.vmap``.
"""

from __future__ import annotations

from typing import Any

import chex
import jax.numpy as jnp
import numpy as np
from flax import struct

PRNGKey = chex.PRNGKey
Array = chex.Array

#: action index -> (d_row, d_col), exactly POGEMA's ``MOVES``.
MOVES_NP = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int32)
MOVES = jnp.asarray(MOVES_NP)
NUM_ACTIONS = 5
ACTION_NAMES = ("wait", "up", "down", "left", "right")


@struct.dataclass
class Task:
    """One MAPF task (an episode's static input).

    Attributes:
      obstacles: (H, W) bool, True = obstacle (possibly padded with obstacles on the bottom/right).
      starts: (N, 2) int32 (row, col).
      goals: (N, G, 2) int32. ``goals[:, 0]`` is each agent's first goal. For ``on_target='restart'``
        (lifelong) ``goals[:, k]`` is the goal given after the k-th arrival; G must exceed the number
        of arrivals an agent can make (``max_episode_steps`` is always enough). For other modes G == 1.
      map_shape: (2,) int32, the unpadded (H, W) of the map, so padding can be undone on the host.
    """

    obstacles: Array
    starts: Array
    goals: Array
    map_shape: Array

    @property
    def num_agents(self) -> int:
        return self.starts.shape[-2]

    @property
    def first_goals(self) -> Array:
        """(..., N, 2) int32: each agent's first goal. ``goals`` keeps a goal *sequence* axis G so one
        Task type serves every on_target mode (G == 1 except for lifelong 'restart' tasks)."""
        return self.goals[..., 0, :]


@struct.dataclass
class EnvState:
    """State of one episode. All fields are arrays so the state is a pytree that vmaps.

    Attributes:
      obstacles: (H, W) bool.
      positions: (N, 2) int32, current cells (row, col). A finished agent under ``on_target='finish'``
        keeps reporting its goal cell, but occupies nothing.
      goals: (N, 2) int32, current goals.
      goal_queue: (N, G, 2) int32, the task's goal sequence (restart mode consumes it).
      goal_index: (N,) int32, index of the current goal in ``goal_queue``.
      active: (N,) bool, False once an agent finished under ``on_target='finish'``.
      step: () int32, number of steps taken so far.
      done: () bool, terminated or truncated (further steps are no-ops).
      streak_start: (N,) int32, step index from which the agent has stayed on its goal, -1 if not on
        it (pogema's SumOfCostsAndMakespanMetric state, set for everyone on the final step; metrics).
      arrived_step: (N,) int32, step index of first arrival (finish mode), -1 if never.
      num_arrivals: (N,) int32, number of goal arrivals (restart throughput).
      map_shape: (2,) int32, unpadded map size.
    """

    obstacles: Array
    positions: Array
    goals: Array
    goal_queue: Array
    goal_index: Array
    active: Array
    step: Array
    done: Array
    streak_start: Array
    arrived_step: Array
    num_arrivals: Array
    map_shape: Array


@struct.dataclass
class StepInfo:
    """What one step did. Shapes per episode.

    Attributes:
      moved: (N,) bool, agent changed cell this step.
      blocked: (N,) bool, agent asked to move to a free cell (not an obstacle) but stayed.
      on_goal: (N,) bool, agent on its (pre-reassignment) goal after the move and active before the
        step (pogema's ``was_on_goal``, i.e. its reward).
      terminated: (N,) bool, POGEMA's terminated flags.
      truncated: () bool, time limit reached.
      done: () bool, episode over (all terminated or truncated).
      invalid_action: (N,) bool, action outside 0..4 (treated as wait inside jit).
    """

    moved: Array
    blocked: Array
    on_goal: Array
    terminated: Array
    truncated: Array
    done: Array
    invalid_action: Array


@struct.dataclass
class Observation:
    """What a policy sees for one episode (global arrays; policies crop their own windows).

    Built by the runner from ``EnvState`` plus the cost-to-go cache; the environment itself knows
    nothing about policies or cost-to-go.

    Attributes:
      obstacles: (H, W) bool.
      positions: (N, 2) int32.
      goals: (N, 2) int32.
      fields: (N, H, W) float32 cost-to-go of each agent to its own current goal (static unit weights
        unless a wrapper such as STEAM replaced them). ``+inf`` = obstacle / unreachable.
      active: (N,) bool.
      last_actions: (N,) int32, actions chosen at the previous step, -1 before the first step.
      step: () int32.
      next_goals: (N, 2) int32, the goal each agent gets after its current one (lifelong tasks:
        ``goal_queue[goal_index + 1]``), or its current goal where there is none (one-shot modes, end
        of the queue). ``None`` (observations built by hand) means "same as ``goals``". PRIMAL2 reads it.

    The observation radius is static (``EnvConfig.obs_radius``), so it is not a field.
    """

    obstacles: Array
    positions: Array
    goals: Array
    fields: Array
    active: Array
    last_actions: Array
    step: Array
    next_goals: Array = None


PolicyState = Any
Params = Any
