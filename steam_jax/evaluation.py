"""Batched evaluation: episode specs -> exact POGEMA tasks -> one jitted vmapped rollout per chunk.

Host code only at the edges: building tasks (through ``pogema_bridge``, so every task is exactly the one
pogema 1.4.0 / pogema-toolbox would create), chunking, timing, and writing results. The rollout itself
is ``runner.batch_rollout`` under one ``jax.jit`` per (num_agents, padded map shape, chunk size).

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
from typing import Any, Callable, Iterable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from steam_jax import distributed, report
from steam_jax import env as env_lib
from steam_jax import runner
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


@dataclass(frozen=True)
class EpisodeSpec:
    """One evaluation episode: a named map string, an agent count and a task seed."""

    map_name: str
    map_str: str
    num_agents: int
    seed: int


def make_specs(maps: dict[str, str], agents: Iterable[int], seeds: Iterable[int]) -> list[EpisodeSpec]:
    """Cartesian grid (pogema-toolbox ``grid_search`` order: maps x agents x seeds)."""
    agents, seeds = list(agents), list(seeds)
    if not maps:
        raise ValueError("no maps selected (check --maps / --map-names)")
    if not agents or any(int(a) < 1 for a in agents):
        raise ValueError(f"agent counts must be positive integers, got {agents}")
    return [EpisodeSpec(name, m, int(a), int(s)) for name, m in maps.items() for a in agents for s in seeds]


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


def build_arm(policy_name, checkpoint, steam_cfg, shield, stall, max_episode_steps: int = 128, collision_system: str = "soft",
              dtype: str | None = None, on_target: str = "nothing"):
    """(policy, filters) for one algorithm; STEAM wraps the base policy when steam_cfg is given, set
    to the env's ``max_episode_steps`` (horizon 'full') and ``on_target``.
    ``dtype``: the network's compute dtype (``make_policy``; None = float32, refused for greedy/lacam)."""
    from steam_jax.policies.registry import make_policy

    pol = make_policy(policy_name, checkpoint=checkpoint, max_episode_steps=max_episode_steps, dtype=dtype)
    if steam_cfg is not None:
        from steam_jax import steam

        pol = steam.wrap(pol, arm_steam_config(steam_cfg, max_episode_steps, on_target))
    return pol, make_filters(shield, stall, collision_system)


def arm_steam_config(steam_cfg, max_episode_steps: int, on_target: str):
    """The ``SteamConfig`` ``build_arm`` wraps with: ``steam_cfg`` set to the env it runs, i.e. its
    ``episode_steps`` (which bounds horizon 'full') and its ``on_target`` rule."""
    import dataclasses

    if steam_cfg.full_horizon and steam_cfg.episode_steps != max_episode_steps:
        steam_cfg = dataclasses.replace(steam_cfg, episode_steps=max_episode_steps)
    if steam_cfg.on_target != on_target:  # the prediction removes arrivals as the env does
        steam_cfg = dataclasses.replace(steam_cfg, on_target=on_target)
    return steam_cfg


def _chunks(seq, size):
    for i in range(0, len(seq), size):
        yield seq[i : i + size]


def evaluate(
    env_config: env_lib.EnvConfig,
    policy,
    params,
    specs: Sequence[EpisodeSpec],
    *,
    algorithm: str,
    seed: int = 0,
    chunk_size: int = 64,
    filters: Sequence[Any] = (),
    action_mode: str | None = None,
    temperature: float = 1.0,
    progress: bool = True,
    devices: Sequence[Any] | None = None,
    mesh: Any | None = None,
    sweep_labels: Sequence[str] | None = None,
    done: dict[tuple[int, int], dict] | None = None,
    on_chunk: Callable[[dict[tuple[int, int], dict]], None] | None = None,
    tasks: Sequence[Task] | None = None,
    accumulators: Sequence[Any] | None = None,
) -> list[dict]:
    """Evaluate ``policy`` on every spec; returns pogema-toolbox result records (one per episode).

    Episodes are grouped by agent count (one compiled function per group: maps padded to the group's
    largest shape), split into chunks of ``chunk_size`` (a progress bar advances per chunk). The PRNG
    key of episode k is ``fold_in(PRNGKey(seed), k)`` with k its index in ``specs``, so results do not
    depend on chunking or on the number of devices.

    ``devices``: shard each chunk's episode axis over these devices (``jax.sharding.NamedSharding``
    on a 1-D mesh); the chunk is padded to a multiple of their number. ``None`` = default device.
    ``mesh``: instead of ``devices``, a ``jax.sharding.Mesh`` (episodes split over all its axes). Either
    may span the processes of a ``jax.distributed`` job (``steam_jax.distributed``): every process then
    calls ``evaluate`` with the same arguments, supplies its devices' shards, and every process gets all
    records (the caller writes them on process 0 only).

    ``sweep_labels``: ``params`` carries a leading axis of P hyper-parameter settings and the whole
    grid runs in one compiled function (``runner.sweep_rollout``); record ``algorithm`` is
    ``algorithm + sweep_labels[p]``.

    ``action_mode``: 'argmax' or 'sample'; None = the policy's ``default_action_mode``. Every record
    says which was used (``record["action_mode"]``, plus ``record["temperature"]`` when sampling), and
    a policy with a compute dtype (``policy.dtype``) its dtype (``record["dtype"]``).

    Resuming (``steam_jax.resumable``): ``done`` maps (label index, spec index) to records finished
    earlier; those episodes are not run again and their records take their place in the returned
    list, so it equals an uninterrupted run's (episode keys do not depend on chunking).
    ``on_chunk(new)`` is called after every chunk with that chunk's records keyed the same way.

    ``tasks``: the tasks of ``specs``, one each, made beforehand (``load_task_bundle`` where pogema is
    not installed); default ``task_for_spec`` of every spec. Each must have the spec's agent count.

    ``accumulators``: per-step metrics (``metrics.Accumulator``) whose values join every record's
    ``metrics``; None = PRIMAL2's reward (``primal2_reward``, ``primal2_reward_stale``), which the
    tables show.

    A STEAM policy's records hold its whole setting (``record["steam"]``, ``steam.policy_record``:
    every ``SteamConfig`` field and the traced ``SteamParams`` values of the record's sweep setting).
    A policy whose state holds STEAM's diagnostics (``steam.find_diagnostics``) adds the
    ``steam.COUNTERS`` to every record's ``metrics``: points found and kept, re-routes and delays
    dropped, pairs never formed, each summed over the episode's updates (docs/steam.md,
    "Diagnostics"). Records of other policies have none of these keys.

    Everything is validated before anything is compiled (ValueError): the policy against the env
    (``Policy.episode_steps``, ``Policy.on_target``), ``params`` (``Policy.check_params``; a sweep's whole grid), the tasks.
    """
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    action_mode = resolve_action_mode(policy, action_mode)
    if accumulators is None:
        from steam_jax.policies.primal2.rewards import primal2_reward_accumulator

        accumulators = (primal2_reward_accumulator(),)
    from steam_jax import steam

    filters = tuple(filters)
    runner.check_static(env_config, policy, filters, tuple(f.params for f in filters), tuple(accumulators))
    episode_params = policy.episode_params
    if episode_params is None and policy.check_params is not None:
        policy.check_params(params)
    done = dict(done or {})
    if tasks is None:
        tasks = [task_for_spec(s, env_config) for s in specs]  # validates everything before any jit
    else:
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
    base_key = jax.random.PRNGKey(seed)
    labels = list(sweep_labels) if sweep_labels is not None else [""]
    # the whole STEAM setting of each label, recorded with every record (None: no STEAM)
    settings = [steam.policy_record(policy, params, li if sweep_labels is not None else None) for li in range(len(labels))]
    order: dict[int, list[int]] = {}
    for k, s in enumerate(specs):
        if all((li, k) in done for li in range(len(labels))):
            continue
        order.setdefault(s.num_agents, []).append(k)

    sharding = None
    ndev = 1
    if mesh is not None and devices is not None:
        raise ValueError("give devices or mesh, not both")
    if mesh is None and devices is not None and len(devices) > 1:
        mesh = distributed.episode_mesh(devices)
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
        bar = tqdm(total=len(specs), initial=len(specs) - n_left, desc=f"eval {algorithm}", unit="ep", leave=False)
    kw = dict(filters=filters, action_mode=action_mode, temperature=temperature, accumulators=tuple(accumulators))
    dtype = policy.dtype  # network compute dtype; None for greedy / lacam
    if episode_params is not None and sweep_labels is not None:
        raise ValueError(f"policy {policy.name!r} has per-episode params and cannot be swept")
    if episode_params is not None:  # host-side per-episode params (e.g. a planner's solution)
        fn = runner.make_batch_rollout_fn(env_config, policy, params_axis=0, **kw)
    elif sweep_labels is None:
        fn = runner.make_batch_rollout_fn(env_config, policy, **kw)
    else:
        fn = jax.jit(lambda p, t, k: runner.sweep_rollout(env_config, policy, p, t, k, **kw))
    if mesh is not None:  # each device runs its own episodes, no collective inside the loop
        fn = distributed.over_episodes(fn, mesh, params_per_episode=episode_params is not None,
                                       sweep=sweep_labels is not None)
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
            if sweep_labels is None:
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
                        "algorithm": algorithm + label,
                        "action_mode": action_mode,
                    }
                    if dtype is not None:
                        rec["dtype"] = str(dtype)
                    if settings[li] is not None:
                        rec["steam"] = settings[li]
                    if action_mode == "sample":
                        rec["temperature"] = float(temperature)
                    results[li][k] = rec
                    chunk_records[(li, k)] = rec
            if on_chunk is not None:
                on_chunk(chunk_records)
            if bar is not None:
                bar.update(len(chunk))
    if bar is not None:
        bar.close()
    return [r for per_label in results for r in per_label if r is not None]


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
