"""Batched evaluation: a plan (``eval_plan.EvalPlan``) -> exact POGEMA tasks -> one jitted vmapped
rollout per chunk.

``prepare(plan)`` validates and builds a plan before anything is compiled; ``evaluate(plan)`` runs
it, resuming through a ``resumable`` run; ``evaluate_policy`` runs a policy object you built yourself
through the same checks and rollouts. Host code only at the edges: building tasks (through
``pogema_bridge``, so every task is exactly the one pogema 1.4.0 / pogema-toolbox would create),
chunking, timing, and writing results. The rollout itself is ``runner.batch_rollout`` under one
``jax.jit`` per (num_agents, padded map shape, chunk size).

Results use pogema-toolbox's layout: a list of
``{"metrics": {...}, "env_grid_search": {"map_name", "num_agents", "seed"}, "algorithm": alias}``, plus
``"action_mode"`` (and ``"temperature"`` when sampling; ``"dtype"``, the network's compute dtype, for
mapf-gpt / primal2; ``"steam"``, the whole STEAM setting, for STEAM arms, whose ``metrics`` also hold
``steam.COUNTERS``), which the toolbox's views ignore.

Runtime: the compiled chunk is timed on the host after compilation (compile time excluded).
``runtime`` per episode = chunk wall time / episodes in the chunk (amortised), and
``runtime_per_step`` = chunk wall time / (episodes x steps of the chunk's longest episode), i.e. the
amortised wall time of one episode-step on this device. Both are in seconds.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from steam_jax import distributed, report
from steam_jax import env as env_lib
from steam_jax import runner
from steam_jax.eval_plan import (  # EpisodeSpec, make_specs: evaluation's names too
    Arm, EpisodeSpec, EvalPlan, arm_steam_config, check_plan, make_specs, plan_record)  # noqa: F401
from steam_jax.policies.base import resolve_action_mode
from steam_jax.types import Task

METRIC_KEYS = ("CSR", "ISR", "SoC", "makespan", "runtime_per_step", "agent_density")
#: the table columns per on_target mode (pogema defines SoC / makespan only for 'nothing')
#: plus PRIMAL2's reward per agent (docs/primal2.md); its stale variant differs only where agents finish
TABLE_KEYS = {
    "nothing": METRIC_KEYS + ("primal2_reward",),
    "finish": ("CSR", "ISR", "ep_length", "runtime_per_step", "agent_density", "primal2_reward", "primal2_reward_stale"),
    "restart": ("avg_throughput", "runtime_per_step", "agent_density", "primal2_reward"),
}


def table_keys(on_target: str, policies: Sequence[str]) -> tuple[str, ...]:
    """``TABLE_KEYS[on_target]``, with PRIMAL2's reward columns only when a ``primal2`` arm is in the table
    (every record still holds the rewards; for other policies they are not a quantity anyone reads)."""
    keys = TABLE_KEYS[on_target]
    if "primal2" in policies:
        return keys
    return tuple(k for k in keys if not k.startswith("primal2_reward"))


def task_for_spec(spec: EpisodeSpec, env_config: env_lib.EnvConfig) -> Task:
    """The exact pogema task of ``GridConfig(map=..., num_agents=..., seed=...)`` (raises ValueError,
    also for a lettered map whose fixed goal is unreachable from its start, which pogema accepts)."""
    from pogema import GridConfig  # host edge

    from steam_jax import pogema_bridge
    from steam_jax.tasks import check_fixed_agents_reachable

    check_fixed_agents_reachable(spec.map_str, spec.map_name)

    try:
        gc = GridConfig(
            map=spec.map_str,
            num_agents=spec.num_agents,
            seed=spec.seed,
            obs_radius=env_config.obs_radius,
            max_episode_steps=env_config.max_episode_steps,
            on_target=env_config.on_target,
            collision_system=env_config.collision_system,
            observation_type="MAPF",
        )
        return pogema_bridge.task_from_grid_config(gc)
    except (OverflowError, ValueError) as e:  # pogema raises OverflowError when agents do not fit
        raise ValueError(
            f"cannot place {spec.num_agents} agents on map {spec.map_name!r} (seed {spec.seed}): {e}"
        ) from e


#: the EnvConfig fields that task_for_spec hands to pogema's GridConfig: a task bundle made under other
#: values would not hold the tasks of this run
TASK_ENV_FIELDS = ("obs_radius", "max_episode_steps", "on_target", "collision_system")
_BUNDLE_FORMAT = 1


def _spec_id(spec: EpisodeSpec) -> tuple:
    import hashlib

    return (spec.map_name, int(spec.num_agents), int(spec.seed), hashlib.sha256(spec.map_str.encode()).hexdigest())


def save_task_bundle(path, specs: Sequence[EpisodeSpec], env_config: env_lib.EnvConfig):
    """Write the exact pogema tasks of ``specs`` to one ``.npz``, so they can be evaluated where pogema
    is not installed (the device machine): ``evaluate(..., tasks=load_task_bundle(...))``.

    Made here with pogema (``task_for_spec``), written atomically. It holds the benchmark's maps, so
    keep it in an ignored folder, never in the repository. Returns the path.
    """
    import json

    from steam_jax._io import atomic_write

    specs = list(specs)
    if not specs:
        raise ValueError("no episode specs to bundle")
    tasks = [task_for_spec(s, env_config) for s in specs]  # every spec validated before anything is written
    manifest = {"format": _BUNDLE_FORMAT, "env": {f: getattr(env_config, f) for f in TASK_ENV_FIELDS},
                "specs": [list(_spec_id(s)) for s in specs]}
    arrays = {"manifest": np.frombuffer(json.dumps(manifest).encode(), np.uint8)}
    for k, t in enumerate(tasks):
        for field in ("obstacles", "starts", "goals", "map_shape"):
            arrays[f"{k}.{field}"] = np.asarray(getattr(t, field))
    return atomic_write(path, lambda f: np.savez_compressed(f, **arrays))


def load_task_bundle(path, specs: Sequence[EpisodeSpec], env_config: env_lib.EnvConfig) -> list[Task]:
    """The tasks of ``specs`` from a bundle written by ``save_task_bundle`` (it may hold more episodes).

    Refuses a bundle made under other task-relevant env settings (``TASK_ENV_FIELDS``) and names the
    first spec it lacks (map name, agents, seed and the map text's hash must all match).
    """
    import json
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"task bundle {path} does not exist")
    with np.load(path) as z:
        manifest = json.loads(z["manifest"].tobytes().decode())
        if manifest.get("format") != _BUNDLE_FORMAT:
            raise ValueError(f"task bundle {path}: format {manifest.get('format')!r}, expected {_BUNDLE_FORMAT}")
        want = {f: getattr(env_config, f) for f in TASK_ENV_FIELDS}
        if manifest["env"] != want:
            raise ValueError(f"task bundle {path} was made with env settings {manifest['env']}, this run uses {want}")
        index = {tuple(sid): k for k, sid in enumerate(manifest["specs"])}
        out = []
        for s in specs:
            k = index.get(_spec_id(s))
            if k is None:
                raise ValueError(f"task bundle {path} has no task for map {s.map_name!r} with {s.num_agents} agents "
                                 f"and seed {s.seed} (or its map text differs); make it for these episodes")
            out.append(Task(**{f: np.asarray(z[f"{k}.{f}"]) for f in ("obstacles", "starts", "goals", "map_shape")}))
    return out


def stack_tasks(tasks: Sequence[Task], shape: tuple[int, int] | None = None) -> Task:
    """Stack tasks with the same N into a batch (leading axis), padding every map with obstacles on the
    bottom/right to ``shape`` (default: the largest map among ``tasks``). Coordinates do not change."""
    from steam_jax import tasks as tasks_lib

    return tasks_lib.batch_tasks(tasks, shape)


def make_filters(shield, stall, collision_system: str = "soft"):
    """Action filters in application order: stall escape, then the CS-PIBT shield (so a random stall
    move is made collision-free). The shield must know the env's collision system."""
    if shield in (None, "none") and not stall:
        return ()  # no import of the shields package when no filter is used
    from steam_jax import shields

    return tuple(shields.make_filters(shield, stall or None, collision_system=collision_system))


@dataclass(frozen=True)
class BuiltArm:
    """An arm ready to run (``build_arm``): the policy, its params (a sweep grid's: leading axis P,
    one ``labels`` entry per setting), the filters and the resolved action selection."""

    alias: str
    policy: Any
    params: Any
    filters: tuple = ()
    action_mode: str = "argmax"
    temperature: float = 1.0
    seed: int = 0
    labels: tuple[str, ...] | None = None


def build_arm(arm: Arm, env_config: env_lib.EnvConfig) -> BuiltArm:
    """The policy (``make_policy(arm.policy, **arm.options)``; wrapped with STEAM set to the env's
    ``max_episode_steps`` and ``on_target`` when ``arm.steam`` is given; its params swept over
    ``arm.sweep``) and the filters of one arm. A builder's ValueError is re-raised naming the arm."""
    from steam_jax.policies.registry import make_policy

    try:
        pol = make_policy(arm.policy, checkpoint=arm.checkpoint, dtype=arm.dtype,
                          max_episode_steps=env_config.max_episode_steps, **dict(arm.options))
        if arm.steam is not None:
            from steam_jax import steam

            pol = steam.wrap(pol, arm_steam_config(arm.steam, env_config.max_episode_steps, env_config.on_target))
        params, labels = pol.params, None
        if arm.sweep:
            from steam_jax import sweep

            params, labels, _ = sweep.make_param_grid(pol.params, dict(arm.sweep))
        mode = resolve_action_mode(pol, arm.action_mode)
        filters = make_filters(arm.shield, arm.stall_escape, env_config.collision_system)
    except ValueError as e:
        if type(e) is not ValueError:  # e.g. MissingCheckpointError: its own message says it all
            raise
        raise ValueError(f"arm {arm.alias!r}: {e}") from None
    return BuiltArm(arm.alias, pol, params, filters, mode, float(arm.temperature), int(arm.seed),
                    None if labels is None else tuple(labels))


def _check_arm(env_config, arm: BuiltArm, accumulators) -> None:
    """The built arm against the env, before anything is compiled (ValueError)."""
    policy = arm.policy
    runner.check_static(env_config, policy, arm.filters, tuple(f.params for f in arm.filters), tuple(accumulators))
    if policy.episode_params is not None and arm.labels is not None:
        raise ValueError(f"policy {policy.name!r} has per-episode params and cannot be swept")
    if policy.episode_params is None and policy.check_params is not None:
        policy.check_params(arm.params)


def _check_tasks(env_config, specs, tasks) -> list[Task]:
    """``tasks`` (one per spec, checked against it and the env), or every spec's pogema task."""
    if tasks is None:
        return [task_for_spec(s, env_config) for s in specs]  # validates everything before any jit
    tasks = list(tasks)
    if len(tasks) != len(specs):
        raise ValueError(f"got {len(tasks)} tasks for {len(specs)} episode specs")
    for k, (s, t) in enumerate(zip(specs, tasks)):
        if t.starts.shape[0] != s.num_agents:
            raise ValueError(f"task {k} has {t.starts.shape[0]} agents, its spec ({s.map_name!r}, seed {s.seed}) "
                             f"{s.num_agents}")
        try:
            env_lib.check_task(env_config, t)
        except ValueError as e:
            raise ValueError(f"task {k} ({s.map_name!r}, seed {s.seed}): {e}") from None
    return tasks


def _default_accumulators(accumulators):
    if accumulators is not None:
        return tuple(accumulators)
    from steam_jax.policies.primal2.rewards import primal2_reward_accumulator

    return (primal2_reward_accumulator(),)


@dataclass(frozen=True)
class Prepared:
    """A validated, built plan (``prepare``): what ``evaluate`` runs and ``record`` (``plan_record``)
    is what a resumable run stores."""

    plan: EvalPlan
    arms: tuple[BuiltArm, ...]
    tasks: tuple
    accumulators: tuple
    record: dict


def prepare(plan: EvalPlan, *, tasks: Sequence[Task] | None = None, accumulators: Sequence[Any] | None = None) -> Prepared:
    """The one validation of a plan, before anything is compiled (ValueError naming the problem):
    its data (``check_plan``), every arm built (``build_arm``) and checked against the env (the
    policy's ``episode_steps`` / ``on_target``, ``check_params`` of its params, a sweep's whole grid),
    and the tasks: ``tasks`` (one per spec, made beforehand, e.g. ``load_task_bundle`` where pogema is
    not installed) or ``task_for_spec`` of every spec.

    ``accumulators``: per-step metrics (``metrics.Accumulator``) whose values join every record's
    ``metrics``; None = PRIMAL2's reward (``primal2_reward``, ``primal2_reward_stale``)."""
    check_plan(plan)
    accumulators = _default_accumulators(accumulators)
    arms = tuple(build_arm(a, plan.env) for a in plan.arms)
    for a in arms:
        _check_arm(plan.env, a, accumulators)
    tasks = tuple(_check_tasks(plan.env, plan.specs, tasks))
    return Prepared(plan, arms, tasks, accumulators, plan_record(plan, [a.policy for a in arms]))


def evaluate(plan: EvalPlan | Prepared, *, run=None, progress: bool = True, devices: Sequence[Any] | None = None,
             mesh: Any | None = None, tasks: Sequence[Task] | None = None,
             accumulators: Sequence[Any] | None = None) -> list[dict]:
    """Run every arm of ``plan`` on every episode; returns pogema-toolbox result records, arm by arm
    (one per episode, per sweep setting).

    ``plan``: an ``EvalPlan`` (validated and built by ``prepare`` first, with ``tasks`` and
    ``accumulators``) or one ``prepare`` returned.

    Episodes are grouped by agent count (one compiled function per group: maps padded to the group's
    largest shape), split into chunks of the arm's chunk size (a progress bar advances per chunk).
    The PRNG key of episode k is ``fold_in(PRNGKey(arm.seed), k)`` with k its index in
    ``plan.specs``, so an episode's task and key depend neither on chunking nor on the number of
    devices (float sums such as STEAM's corrected logits may still round differently in another
    batch shape: docs/steam.md, "Performance notes").

    ``devices``: shard each chunk's episode axis over these devices (``jax.sharding.NamedSharding``
    on a 1-D mesh); the chunk is padded to a multiple of their number. ``None`` = default device.
    ``mesh``: instead of ``devices``, a ``jax.sharding.Mesh`` (episodes split over all its axes). Either
    may span the processes of a ``jax.distributed`` job (``steam_jax.distributed``): every process then
    calls ``evaluate`` with the same plan, supplies its devices' shards, and every process gets all
    records (give ``run`` on process 0 only: it alone writes).

    ``run``: where finished work is kept (``resumable.PartialRun.open(out, prepared.record, ...)`` for
    one results file, ``resumable.RunDir.open(...)`` for one file per arm): an arm it holds as finished
    is read back, episodes it holds are not run again (their records take their place, so the list
    equals an uninterrupted run's), every chunk is added to it, every arm's records are handed to it
    when the arm is complete, and all records at the end (``run.finish``).

    Records: ``{"metrics", "env_grid_search": {map_name, num_agents, seed}, "algorithm": alias (+ the
    sweep label), "action_mode"}`` plus ``"temperature"`` when sampling, ``"dtype"`` for a policy with
    a compute dtype and ``"steam"`` (``steam.policy_record``: every ``SteamConfig`` field and the
    traced values of the record's setting) for a STEAM arm, whose ``metrics`` also hold
    ``steam.COUNTERS`` when its state carries STEAM's diagnostics (docs/steam.md, "Diagnostics")."""
    if not isinstance(plan, Prepared):
        plan = prepare(plan, tasks=tasks, accumulators=accumulators)
    elif tasks is not None or accumulators is not None:
        raise ValueError("give tasks / accumulators to prepare, not with a prepared plan")
    if run is not None and not distributed.is_main():
        raise ValueError("in a multi-process job only process 0 keeps the run (it alone writes)")
    mesh = _mesh(devices, mesh)
    finished = {a.alias: run.finished(a.alias) for a in plan.arms} if run is not None else {}
    skip = {a.alias for a in plan.arms if finished.get(a.alias) is not None}
    if distributed.is_multi_process():  # every process skips the arms process 0 has finished
        skip = {plan.arms[i].alias for i, _ in distributed.broadcast_pairs(
            [(i, 0) for i, a in enumerate(plan.arms) if a.alias in skip])}
    results = []
    for spec_arm, arm in zip(plan.plan.arms, plan.arms):
        if arm.alias in skip:
            results += finished.get(arm.alias) or []
            continue
        chunk = plan.plan.chunk_size if spec_arm.chunk_size is None else spec_arm.chunk_size
        recs = run_arm(plan.plan.env, arm, plan.plan.specs, plan.tasks, chunk_size=chunk,
                       accumulators=plan.accumulators, progress=progress, mesh=mesh, done=_done(run, arm.alias),
                       on_chunk=(lambda new, a=arm.alias: run.add(a, new)) if run is not None else None)
        if run is not None:
            run.arm_done(arm.alias, recs)
        results += recs
    if run is not None:
        run.finish(results)
    return results


def _mesh(devices, mesh):
    """The mesh ``devices`` (more than one) make, or ``mesh``; None: the default device."""
    if mesh is not None and devices is not None:
        raise ValueError("give devices or mesh, not both")
    if mesh is None and devices is not None and len(devices) > 1:
        return distributed.episode_mesh(devices)
    return mesh


def _done(run, alias):
    """A resumed run's finished records. In a multi-process job only process 0 holds the run; the
    others learn which episodes it has (their records stay None) so every process runs the same chunks."""
    have = run.done(alias) if run is not None else {}
    if not distributed.is_multi_process():
        return have
    pairs = distributed.broadcast_pairs(sorted(have))
    return have if distributed.is_main() else dict.fromkeys(pairs)


def evaluate_policy(env_config: env_lib.EnvConfig, policy, params, specs: Sequence[EpisodeSpec], *, algorithm: str,
                    seed: int = 0, chunk_size: int = 64, filters: Sequence[Any] = (), action_mode: str | None = None,
                    temperature: float = 1.0, sweep_labels: Sequence[str] | None = None,
                    tasks: Sequence[Task] | None = None, accumulators: Sequence[Any] | None = None,
                    progress: bool = True, devices: Sequence[Any] | None = None, mesh: Any | None = None,
                    done: dict[tuple[int, int], dict] | None = None,
                    on_chunk: Callable[[dict[tuple[int, int], dict]], None] | None = None) -> list[dict]:
    """A policy object you built yourself (registered or not) on ``specs``: one arm of ``evaluate``,
    checked the same way before anything is compiled, with the same records.

    ``params``: the policy's params, or with ``sweep_labels`` a grid of P settings on a leading axis
    (``sweep.make_param_grid``), run in one compiled function, record ``algorithm`` + label.
    ``done`` maps (label index, spec index) to records finished earlier (not run again);
    ``on_chunk(new)`` gets every chunk's records keyed the same way (``resumable.PartialRun``)."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    arm = BuiltArm(algorithm, policy, params, tuple(filters), resolve_action_mode(policy, action_mode),
                   float(temperature), int(seed), None if sweep_labels is None else tuple(sweep_labels))
    accumulators = _default_accumulators(accumulators)
    _check_arm(env_config, arm, accumulators)
    tasks = _check_tasks(env_config, specs, tasks)
    return run_arm(env_config, arm, list(specs), tasks, chunk_size=chunk_size, accumulators=accumulators,
                   progress=progress, mesh=_mesh(devices, mesh), done=done, on_chunk=on_chunk)


def run_arm(env_config, arm: BuiltArm, specs, tasks, *, chunk_size: int, accumulators, progress: bool = True,
            mesh=None, done=None, on_chunk=None) -> list[dict]:
    """The rollouts of one checked arm (``evaluate`` / ``evaluate_policy`` check first): chunked jitted
    batches, timed after compilation; ``done`` / ``on_chunk`` as in ``evaluate_policy``."""
    from steam_jax import steam

    policy, params, labels_given = arm.policy, arm.params, arm.labels
    episode_params = policy.episode_params
    done = dict(done or {})
    base_key = jax.random.PRNGKey(arm.seed)
    labels = list(labels_given) if labels_given is not None else [""]
    # the whole STEAM setting of each label, recorded with every record (None: no STEAM)
    settings = [steam.policy_record(policy, params, li if labels_given is not None else None) for li in range(len(labels))]
    order: dict[int, list[int]] = {}
    for k, s in enumerate(specs):
        if all((li, k) in done for li in range(len(labels))):
            continue
        order.setdefault(s.num_agents, []).append(k)

    sharding = None
    ndev = 1
    if mesh is not None:
        ndev = mesh.size
        sharding = distributed.episode_sharding(mesh)
        if episode_params is None:  # shared params: replicated once, over processes too
            params = distributed.put(params, distributed.replicated(mesh))

    results: list[list[dict | None]] = [[done.get((li, k)) for k in range(len(specs))] for li in range(len(labels))]
    bar = None
    if progress:
        from tqdm import tqdm

        n_left = sum(len(v) for v in order.values())
        bar = tqdm(total=len(specs), initial=len(specs) - n_left, desc=f"eval {arm.alias}", unit="ep", leave=False)
    kw = dict(filters=arm.filters, action_mode=arm.action_mode, temperature=arm.temperature,
              accumulators=tuple(accumulators))
    dtype = policy.dtype  # network compute dtype; None for greedy / lacam
    if episode_params is not None:  # host-side per-episode params (e.g. a planner's solution)
        fn = runner.make_batch_rollout_fn(env_config, policy, params_axis=0, **kw)
    elif labels_given is None:
        fn = runner.make_batch_rollout_fn(env_config, policy, **kw)
    else:
        fn = jax.jit(lambda p, t, k: runner.sweep_rollout(env_config, policy, p, t, k, **kw))
    if mesh is not None:  # each device runs its own episodes, no collective inside the loop
        fn = distributed.over_episodes(fn, mesh, params_per_episode=episode_params is not None,
                                       sweep=labels_given is not None)
    compiled_cache: dict[str, Any] = {}
    for n_agents, idx in order.items():
        group_shape = tuple(int(max(tasks[k].obstacles.shape[i] for k in idx)) for i in (0, 1))
        size = min(chunk_size, len(idx))
        size = -(-size // ndev) * ndev
        for chunk in _chunks(idx, chunk_size):
            # Pad the chunk (repeat the last episode) so one compiled shape serves all chunks.
            pad = chunk + [chunk[-1]] * (size - len(chunk))
            batch = stack_tasks([tasks[k] for k in pad], group_shape)
            keys = jnp.stack([jax.random.fold_in(base_key, k) for k in pad])
            if episode_params is not None:
                params = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[episode_params(tasks[k]) for k in pad])
            if sharding is not None:
                batch, keys = distributed.put((batch, keys), sharding)
                if episode_params is not None:
                    params = distributed.put(params, sharding)
            sig = str(jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), (batch, keys)))
            if sig not in compiled_cache:  # compile once per shape, outside the timed region
                compiled_cache[sig] = fn.lower(params, batch, keys).compile()
            compiled = compiled_cache[sig]
            t0 = time.perf_counter()
            out = compiled(params, batch, keys)
            jax.block_until_ready(out.metrics)
            wall = time.perf_counter() - t0
            m = distributed.to_host(out.metrics)  # all-gathered when the mesh spans processes
            diag = steam.find_diagnostics(out.policy_state)
            if diag is not None:  # STEAM's per-episode counters (steam.COUNTERS) join the metrics
                m.update(distributed.to_host(steam.episode_counters(diag)))
            if labels_given is None:
                m = {name: v[None] for name, v in m.items()}
            steps_max = max(float(np.max(m["steps"])), 1.0)
            chunk_records = {}
            for li, label in enumerate(labels):
                for row, k in enumerate(chunk):
                    spec = specs[k]
                    rec_m = {name: _py(v[li, row]) for name, v in m.items()}
                    rec_m["runtime"] = wall / (len(pad) * len(labels))
                    rec_m["runtime_per_step"] = wall / (len(pad) * len(labels) * steps_max)
                    rec = {
                        "metrics": rec_m,
                        "env_grid_search": {"map_name": spec.map_name, "num_agents": spec.num_agents, "seed": spec.seed},
                        "algorithm": arm.alias + label,
                        "action_mode": arm.action_mode,
                    }
                    if dtype is not None:
                        rec["dtype"] = str(dtype)
                    if settings[li] is not None:
                        rec["steam"] = settings[li]
                    if arm.action_mode == "sample":
                        rec["temperature"] = float(arm.temperature)
                    results[li][k] = rec
                    chunk_records[(li, k)] = rec
            if on_chunk is not None:
                on_chunk(chunk_records)
            if bar is not None:
                bar.update(len(chunk))
    if bar is not None:
        bar.close()
    return [r for per_label in results for r in per_label if r is not None]


def _chunks(seq, size):
    for i in range(0, len(seq), size):
        yield seq[i : i + size]


def _py(x):
    x = np.asarray(x)
    if x.dtype == bool:
        return bool(x)
    if np.issubdtype(x.dtype, np.integer):
        return int(x)
    return float(x)


def mean_ci(values: Sequence[float]) -> tuple[float, float]:
    """Mean and 95% CI half-width (normal approximation, 1.96 * sample std / sqrt(n); 0 for n < 2)."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan")
    if v.size < 2:
        return float(v.mean()), 0.0
    return float(v.mean()), float(1.96 * v.std(ddof=1) / math.sqrt(v.size))


EPISODE_KEY = ("map_name", "num_agents", "seed")


def paired_differences(arm: Sequence[dict], ref: Sequence[dict], keys: Sequence[str],
                       match: Sequence[str] = EPISODE_KEY) -> dict | None:
    """``arm - ref`` per metric over the episodes both played, paired by ``env_grid_search[match]``
    (an episode's map, agent count and seed fix its task and key in ``evaluate``).

    -> ``{"n": pairs, key: (mean, 95% CI half-width)}``, or None when no episode is shared. An episode
    that appears twice in one arm makes the pairing ambiguous: ValueError naming it."""
    def index(records, name):
        out = {}
        for r in records:
            k = tuple(r["env_grid_search"][m] for m in match)
            if k in out:
                raise ValueError(f"episode {dict(zip(match, k))} appears twice in the {name} records; "
                                 "filter them to one arm and one cell before pairing")
            out[k] = r["metrics"]
        return out

    a, b = index(arm, "arm"), index(ref, "ref")
    shared = [k for k in a if k in b]
    if not shared:
        return None
    return {"n": len(shared), **{key: mean_ci([a[k][key] - b[k][key] for k in shared]) for key in keys}}


def summarize(results: Sequence[dict], keys: Sequence[str] = METRIC_KEYS, by: Sequence[str] = ("num_agents",)):
    """Group records by algorithm and ``by`` fields -> list of rows {algorithm, <by>..., episodes, key: (mean, ci)};
    a row of STEAM records also has ``steam_counters``, the ``steam.COUNTERS`` summed over its episodes."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        g = (r["algorithm"],) + tuple(r["env_grid_search"][b] for b in by)
        groups.setdefault(g, []).append(r)
    rows = []
    for g in sorted(groups, key=lambda t: tuple((str(type(x)), x) for x in t[1:]) + (t[0],)):
        recs = groups[g]
        row = {"algorithm": g[0], **{b: v for b, v in zip(by, g[1:])}, "episodes": len(recs)}
        for k in keys:
            vals = [r["metrics"][k] for r in recs if k in r["metrics"]]
            row[k] = mean_ci(vals) if vals else (float("nan"), float("nan"))
        steam_recs = [r for r in recs if "steam_points_found" in r["metrics"]]
        if steam_recs:  # sums, for the table's warning when STEAM dropped anything (report.steam_warnings)
            row["steam_counters"] = report.steam_counter_sums(steam_recs)
        rows.append(row)
    return rows


# Tables are rendered in one place, steam_jax.report; these names stay for the CLI.
_fmt = report.format_value


def format_table(rows, keys: Sequence[str] = METRIC_KEYS, by: Sequence[str] = ("num_agents",)) -> str:
    """Markdown table of ``summarize`` rows (runtime_per_step in ms): ``report.summary_table``."""
    return report.summary_table(rows, keys, by)


def write_json_atomic(path: str, obj) -> None:
    """Write JSON to a temporary file in the same directory, then rename (no partial files)."""
    from steam_jax._io import atomic_write_json

    atomic_write_json(path, obj)
