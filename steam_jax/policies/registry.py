"""Policies by name: ``register`` and ``make_policy`` (jumanji / gymnax style).

The CLI (``--policy``), eval configs (``algorithms.<alias>.name``) and ``evaluation.build_arm`` build
policies through ``make_policy``, so a policy registered here is accepted by name everywhere::

    from steam_jax.policies import registry

    def make_toy(*, max_episode_steps, speed=1.0):      # names the context it needs, plus options
        return Policy(init=stateless_init, apply=..., params={"speed": speed}, name="toy")

    registry.register("toy", make_toy)
    policy = registry.make_policy("toy", speed=2.0)

A builder receives those of ``checkpoint`` (entries with ``weights=True``), ``dtype`` (entries with
``dtypes``) and ``max_episode_steps`` that it names as parameters, plus the caller's options.
Installed packages can register through the ``steam_jax.policies`` entry-point group
(``steam_jax/_registry.py``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable

from steam_jax._registry import Registry, call_builder
from steam_jax.policies.base import Policy

#: compute dtypes of the network policies (``--dtype``); float32 is the library's default. Policies
#: without a network have no dtype: giving one is an error.
DTYPES = ("float32", "bfloat16")
#: ``dtype="auto"`` (the CLI's default for network policies) resolves to one of DTYPES on this machine
AUTO = "auto"
# /proc/cpuinfo flags of bf16 arithmetic: XLA:CPU runs bf16 x bf16 -> f32 dots on them (docs/cpu_stack.md)
BF16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")


@functools.lru_cache(maxsize=4)
def cpu_has_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether this CPU reports bf16 arithmetic (AVX512-BF16 or AMX-BF16) in ``cpuinfo`` (False
    where there is no such file, e.g. macOS)."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "flags":
                    return any(flag in value.split() for flag in BF16_CPU_FLAGS)
    except OSError:
        pass
    return False


@dataclass(frozen=True)
class PolicyEntry:
    """A registered policy.

    Attributes:
      builder: ``builder(**context, **options) -> Policy`` (see the module docstring).
      weights: the policy loads a checkpoint; when False a checkpoint given to it is an error, never
        silently ignored.
      default_checkpoint: ``() -> path`` used when no checkpoint is given (None: the builder gets
        ``checkpoint=None``). It may raise ``policies.checkpoints.MissingCheckpointError``.
      dtypes: network compute dtypes it accepts (``()``: no network, so a dtype is an error).
      description: one line, for listings.
      auto_bf16: ``dtype="auto"`` picks bfloat16 on a CPU with bf16 arithmetic (``cpu_has_bf16``);
        set only where bf16 was measured faster there and argmax-agreeing with float32. Otherwise,
        and on every other backend, "auto" is float32.
    """

    builder: Callable[..., Policy]
    weights: bool = False
    default_checkpoint: Callable[[], str] | None = None
    dtypes: tuple[str, ...] = ()
    description: str = ""
    auto_bf16: bool = False


_POLICIES: Registry[PolicyEntry] = Registry("policy", "steam_jax.policies")


def register(name: str, builder: Callable[..., Policy], *, weights: bool = False,
             default_checkpoint: Callable[[], str] | None = None, dtypes: tuple[str, ...] = (),
             description: str = "", auto_bf16: bool = False, replace: bool = False) -> None:
    """Make ``builder`` available as policy ``name`` (CLI ``--policy name``, eval configs, ``make_policy``).

    ValueError if ``name`` is taken (unless ``replace``) or a dtype is not one of ``DTYPES``."""
    if not callable(builder):
        raise ValueError(f"policy {name!r}: builder must be callable, got {type(builder).__name__}")
    bad = [d for d in dtypes if d not in DTYPES]
    if bad:
        raise ValueError(f"policy {name!r}: unknown dtype(s) {bad}; expected a subset of {DTYPES}")
    if default_checkpoint is not None and not weights:
        raise ValueError(f"policy {name!r}: a default_checkpoint needs weights=True")
    if auto_bf16 and "bfloat16" not in dtypes:
        raise ValueError(f"policy {name!r}: auto_bf16 needs 'bfloat16' among its dtypes")
    _POLICIES.add(name, PolicyEntry(builder, bool(weights), default_checkpoint, tuple(dtypes), description,
                                    bool(auto_bf16)), replace=replace)


def unregister(name: str) -> None:
    """Remove policy ``name`` (ValueError if it is not registered)."""
    _POLICIES.remove(name)


def get(name: str) -> PolicyEntry:
    """The entry of policy ``name``; ValueError listing the registered names if there is none."""
    return _POLICIES.get(name)


def names() -> tuple[str, ...]:
    """Registered policy names, built-ins first."""
    return _POLICIES.names()


def canonical_name(name: str) -> str:
    """The registered name ``name`` stands for (the official spellings 'MAPF-GPT' and 'PRIMAL2' of
    pogema-toolbox configs are aliases); ValueError listing the names if it is unknown."""
    return _POLICIES.canonical(name)


def resolve_dtype(name: str, dtype: str | None) -> str | None:
    """``dtype`` for policy ``name`` with ``"auto"`` resolved on this machine: bfloat16 where the
    entry is ``auto_bf16``, JAX runs on the CPU and the CPU has bf16 arithmetic, else float32.
    Other values are returned as they are (``make_policy`` validates them)."""
    if dtype != AUTO:
        return dtype
    import jax

    entry = get(name)
    if not entry.dtypes:
        raise ValueError(f"policy {name!r} has no compute dtype (it runs no network), but dtype 'auto' was given; "
                         "drop it")
    fast = entry.auto_bf16 and jax.default_backend() == "cpu" and cpu_has_bf16()
    return "bfloat16" if fast else "float32"


def default_checkpoint(name: str) -> str | None:
    """The checkpoint policy ``name`` loads when none is given (None for policies without weights).

    Raises ``steam_jax.policies.checkpoints.MissingCheckpointError`` (a FileNotFoundError and a
    ValueError) naming the missing file and how to get one."""
    entry = get(name)
    return entry.default_checkpoint() if entry.default_checkpoint is not None else None


def make_policy(name: str, *, checkpoint: str | None = None, dtype: str | None = None,
                max_episode_steps: int = 128, **options) -> Policy:
    """Build registered policy ``name``. Built-ins: ``greedy`` (cost-to-go descent; option ``beta``),
    ``mapf-gpt`` (Flax MAPF-GPT from a project checkpoint; option ``chunk_size``), ``primal2`` (the
    Flax PRIMAL2 port from a project checkpoint) and ``lacam`` (the centralised expert's plan,
    replayed; a reference, not a decentralised policy).

    ``dtype``: network compute dtype ('float32', 'bfloat16' or 'auto', see ``resolve_dtype``; None =
    float32), recorded resolved in ``policy.dtype``; refused for policies without a network. ``checkpoint``: refused for policies
    without weights; None = the entry's default checkpoint. ``max_episode_steps``: the episode length,
    for builders that need it (lacam's plan buffer). ``options``: the builder's own keywords."""
    if dtype is not None and dtype not in DTYPES + (AUTO,):
        raise ValueError(f"unknown dtype {dtype!r}; expected one of {DTYPES + (AUTO,)}")
    entry = get(name)
    if dtype == AUTO and entry.dtypes:
        dtype = resolve_dtype(name, dtype)
    if dtype is not None and not entry.dtypes:
        raise ValueError(f"policy {name!r} has no compute dtype (it runs no network), but --dtype {dtype} was given; "
                         "drop --dtype (or choose a network policy: "
                         f"{' or '.join(n for n in names() if get(n).dtypes)})")
    if dtype is not None and dtype not in entry.dtypes:
        raise ValueError(f"policy {name!r} supports the compute dtypes {entry.dtypes}, not {dtype!r}")
    if checkpoint is not None and not entry.weights:
        raise ValueError(f"policy {name!r} takes no checkpoint, but one was given ({checkpoint}); "
                         "drop --checkpoint (or choose a policy that loads weights, e.g. mapf-gpt)")
    if entry.weights and checkpoint is None and entry.default_checkpoint is not None:
        checkpoint = entry.default_checkpoint()
    context = {"max_episode_steps": max_episode_steps}
    if entry.weights:
        context["checkpoint"] = checkpoint
    if entry.dtypes:
        context["dtype"] = dtype
    policy = call_builder(entry.builder, context, options, f"policy {name!r}")
    if not isinstance(policy, Policy):
        raise ValueError(f"policy {name!r}: its builder returned {type(policy).__name__}, not a Policy")
    return policy


#: alias in the style of ``gymnax.make`` / ``jumanji.make``
make = make_policy


# ----------------------------------------------------------------------------------------------------
# built-in policies (their modules are imported when one is built, not when this module is)


def _greedy(*, beta: float = 2.0) -> Policy:
    from steam_jax.policies.greedy import make_greedy_policy

    return make_greedy_policy(beta)


def _mapf_gpt_default() -> str:
    from steam_jax.policies.mapf_gpt.checkpoint import default_checkpoint as lookup

    return lookup()


def _mapf_gpt(*, checkpoint: str, dtype: str | None = None, chunk_size: int | None = None) -> Policy:
    from steam_jax.policies import mapf_gpt

    config, params = mapf_gpt.load_checkpoint(checkpoint)
    return mapf_gpt.make_mapf_gpt_policy(config, params, chunk_size=chunk_size, dtype=dtype or "float32")


def _primal2_default() -> str:
    from steam_jax.policies.primal2.policy import default_checkpoint as lookup

    return lookup()


def _primal2(*, checkpoint: str, dtype: str | None = None) -> Policy:
    from steam_jax.policies.primal2.policy import load_primal2_policy

    return load_primal2_policy(checkpoint, dtype=dtype or "float32")


def _lacam(*, max_episode_steps: int = 128) -> Policy:
    from steam_jax.policies.plan import make_lacam_policy

    return make_lacam_policy(max_episode_steps)


register("greedy", _greedy, description="cost-to-go descent, the training-free baseline")
# MAPF-GPT: bf16 measured faster on AVX512-BF16 / AMX CPUs and argmax-agreeing (experiments/results/mapf_gpt.md)
register("mapf-gpt", _mapf_gpt, weights=True, default_checkpoint=_mapf_gpt_default, dtypes=DTYPES,
         description="MAPF-GPT (Andreychuk et al. 2025) from a project checkpoint", auto_bf16=True)
register("lacam", _lacam, description="the LaCAM expert's plan, replayed (centralised reference)")
register("primal2", _primal2, weights=True, default_checkpoint=_primal2_default, dtypes=DTYPES,
         description="PRIMAL2 (Damani et al. 2021), the Flax port, from a project checkpoint")

_POLICIES.add_alias("MAPF-GPT", "mapf-gpt")  # the spellings of the official pogema-toolbox configs
_POLICIES.add_alias("PRIMAL2", "primal2")

#: the built-in policy names (``names()`` also lists registered ones)
POLICY_NAMES = ("greedy", "mapf-gpt", "lacam", "primal2")
