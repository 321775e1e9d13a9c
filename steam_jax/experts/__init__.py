"""In-repo MAPF expert: LaCAM / LaCAM* with a numba PIBT (swap operation) configuration generator.

Public API:

* :func:`solve` -> :class:`Solution` (raises :class:`NoSolutionError` on unsolvable / timed-out
  instances, ``ValueError`` on malformed input).
* :func:`validate_solution` (raises :class:`InvalidPlanError`), :func:`plan_to_actions`,
  :func:`replay_in_env` (checks a plan in ``steam_jax.env``); :func:`checked_solve` (solve, then both
  checks) and :func:`plan_outcome` ('solved', 'unsolved' or 'invalid').

See docs/expert.md.
"""

from steam_jax.experts.lacam import NoSolutionError, Solution, plan_costs, solve
from steam_jax.experts.validate import (InvalidPlanError, checked_solve, plan_outcome, plan_to_actions, replay_in_env,
                                       validate_solution)

__all__ = [
    "InvalidPlanError",
    "NoSolutionError",
    "Solution",
    "checked_solve",
    "plan_costs",
    "plan_outcome",
    "plan_to_actions",
    "replay_in_env",
    "solve",
    "validate_solution",
]
