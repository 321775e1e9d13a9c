"""The action-filter protocol that the CS-PIBT shield and the stall escape follow.

Like ``policies/base.py`` for policies, this module holds only the protocol, so the filters
(``cs_pibt``, ``stall``) and their composition (``wrappers``) all import it and none imports another
(``wrappers`` -> ``cs_pibt`` -> ``wrappers`` was an import circle).

A filter is a pair of pure functions over ONE episode (vmap for batches), with the same argument
order as a policy's (``params, [state,] obs, ..., key``)::

    fstate = filter.init(fparams, obs, key)                                # once per episode
    actions, fstate = filter.apply(fparams, fstate, obs, logits, actions, key)

It sees the observation, the policy's logits (N, 5) and the actions chosen so far (N,) int32, and
returns the actions to execute. ``fparams`` are traced; static options live in the closure.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from steam_jax.types import Array, Observation, PRNGKey

FilterInit = Callable[[Any, Observation, PRNGKey], Any]
FilterApply = Callable[[Any, Any, Observation, Array, Array, PRNGKey], tuple[Array, Any]]


@dataclass(frozen=True, eq=False)
class ActionFilter:
    """A pure post-processor of chosen actions, for one episode (vmap for batches).

    Compared and hashed by identity (``eq=False``), so a filter (or a tuple of them) can be a static
    argument of ``jax.jit`` even though ``params`` holds arrays.

    Attributes:
      init: ``init(fparams, obs, key) -> fstate`` (a pytree; per-episode memory such as stall counters).
      apply: ``apply(fparams, fstate, obs, logits (N, 5), actions (N,) int32, key) -> (actions, fstate)``.
      params: default ``fparams`` (traced numeric hyper-parameters; static options live in the closure).
      name: for reports.
    """

    init: FilterInit
    apply: FilterApply
    params: Any = None
    name: str = "filter"
