"""Multi-process jobs on ``jax.distributed``: joining, global placement, gathering, agreement checks.

Host plumbing only (no jitted code of its own): the rollout is the same ``runner.batch_rollout`` /
``sweep_rollout`` program; XLA partitions it over a mesh that spans processes because its inputs are
global ``jax.Array``s sharded on the episode axis. Every process runs the same host loop (same specs,
same chunks, same keys), supplies the shards of its own devices and receives every gathered metric.

Call ``initialize`` before anything touches a JAX backend: importing most ``steam_jax`` modules does
(``types.MOVES`` is a device array), so import this module first. It imports only jax and numpy.

Failure behaviour (docs/distributed.md):

* joining: if the job has not assembled within ``init_timeout`` s, a watchdog prints which process
  gave up and why (coordinator unreachable, or not every process joined) and exits with status 2;
  jax's own deadline (a little later) would abort with an anonymous DEADLINE_EXCEEDED instead;
* a process that dies later: within ``heartbeat_timeout`` s every other process stops, naming it:
  either jax's coordination service aborts it ("The following tasks are unhealthy ...: <task I>",
  task I is process I) or, if it is waiting at one of our barriers, ``ProcessFailedError``
  ("process(es) [I] of P stopped sending heartbeats"); which comes first is a race inside jax;
* arguments that differ between processes: ``check_same`` all-gathers a digest before any compute and
  raises ``ValueError`` naming the processes that differ from process 0.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import re
import socket
import sys
import threading
from dataclasses import dataclass
from typing import Any, Sequence

import jax
import numpy as np

#: seconds jax's own join deadline is given beyond ours, so that our message comes first
_JAX_GRACE_S = 10


@dataclass(frozen=True)
class Job:
    """This process's place in the job (after ``initialize``)."""

    process_id: int
    num_processes: int
    coordinator: str | None
    local_devices: int
    global_devices: int


def parse_coordinator(text: str) -> tuple[str, int]:
    """'HOST:PORT' (IPv6 as '[::1]:PORT') -> (host, port); ValueError naming the problem."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host:
        raise ValueError(f"--coordinator expects HOST:PORT, got {text!r}")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"--coordinator port must be an integer, got {port!r} in {text!r}") from None
    if not 1 <= p <= 65535:
        raise ValueError(f"--coordinator port must be in 1..65535, got {p}")
    return host.strip("[]"), p


def validate_args(coordinator, num_processes, process_id, init_timeout, heartbeat_timeout) -> None:
    """Every explicit value checked before joining (None = left to jax's cluster auto-detection)."""
    if coordinator is not None:
        parse_coordinator(coordinator)
    if num_processes is not None and int(num_processes) < 1:
        raise ValueError(f"--num-processes must be >= 1, got {num_processes}")
    if process_id is not None:
        if int(process_id) < 0:
            raise ValueError(f"--process-id must be >= 0, got {process_id}")
        if num_processes is not None and int(process_id) >= int(num_processes):
            raise ValueError(f"--process-id {process_id} is not below --num-processes {num_processes}")
    for name, v in (("--init-timeout", init_timeout), ("--heartbeat-timeout", heartbeat_timeout)):
        if int(v) < 1:
            raise ValueError(f"{name} must be >= 1 second, got {v}")


def _port_open(coordinator: str, timeout: float = 2.0) -> bool:
    host, port = parse_coordinator(coordinator)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def _join_failure(coordinator, num_processes, process_id, init_timeout) -> str:
    who = f"process {process_id} of {num_processes}"
    if coordinator is None:
        return f"{who}: the job did not assemble within {init_timeout} s"
    if process_id == 0:
        others = "process 1" if num_processes == 2 else f"processes 1..{num_processes - 1}"
        return (f"{who}: the job did not assemble within {init_timeout} s: not every process joined the "
                f"coordinator at {coordinator} (start {others} with --coordinator {coordinator} "
                f"--num-processes {num_processes}; each prints 'joined' when it is in)")
    if not _port_open(coordinator):
        return (f"{who}: coordinator {coordinator} unreachable for {init_timeout} s (is process 0 running "
                "there, and is the port open to this host?)")
    return (f"{who}: coordinator {coordinator} is up but the job did not assemble within {init_timeout} s: "
            f"some of the {num_processes} processes did not join (or were started with another --num-processes)")


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    init_timeout: int = 300,
    heartbeat_timeout: int = 100,
    cpu_collectives: str = "gloo",
    announce: bool = True,
) -> Job:
    """Join (or, as process 0, host) a ``jax.distributed`` job; returns this process's ``Job``.

    Values left None come from jax's cluster auto-detection (SLURM under ``srun``, Open MPI, Kubernetes,
    Cloud TPU) and ``JAX_COORDINATOR_ADDRESS``. On CPU the processes' collectives go through gloo
    (``jax_cpu_collectives_implementation``, supported by jax 0.7 and 0.10). A job that has not
    assembled within ``init_timeout`` s ends this process with a message naming it (exit status 2).
    """
    validate_args(coordinator, num_processes, process_id, init_timeout, heartbeat_timeout)
    from jax._src import xla_bridge  # only to turn jax's RuntimeError into an actionable message

    if xla_bridge.backends_are_initialized():
        raise ValueError("jax.distributed must be initialised before any JAX backend starts: call "
                         "steam_jax.distributed.initialize before importing other steam_jax modules")
    jax.config.update("jax_cpu_collectives_implementation", cpu_collectives)
    joined = threading.Event()
    label = (process_id, num_processes)

    def give_up():
        if not joined.is_set():
            pid = label[0] if label[0] is not None else "?"
            n = label[1] if label[1] is not None else "?"
            print(f"steam-jax: error: {_join_failure(coordinator, n, pid, init_timeout)}", file=sys.stderr, flush=True)
            os._exit(2)  # jax's connect cannot be interrupted from Python; leave no half-joined process

    timer = threading.Timer(init_timeout, give_up)
    timer.daemon = True
    timer.start()
    try:
        jax.distributed.initialize(
            coordinator_address=coordinator, num_processes=num_processes, process_id=process_id,
            initialization_timeout=int(init_timeout) + _JAX_GRACE_S, heartbeat_timeout_seconds=int(heartbeat_timeout),
        )
    except (ValueError, TypeError) as e:  # e.g. nothing to auto-detect
        timer.cancel()
        raise ValueError(f"cannot start the multi-process job: {e} (give --coordinator HOST:PORT, "
                         "--num-processes P and --process-id I, or run under srun / mpirun)") from e
    finally:
        joined.set()
        timer.cancel()
    job = Job(jax.process_index(), jax.process_count(), coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS"),
              jax.local_device_count(), jax.device_count())
    if announce:
        print(f"steam-jax: process {job.process_id} of {job.num_processes} joined the job"
              f"{' at ' + job.coordinator if job.coordinator else ''} ({job.local_devices} local / "
              f"{job.global_devices} global devices, {jax.default_backend()})", file=sys.stderr, flush=True)
    return job


def is_multi_process() -> bool:
    return jax.process_count() > 1


def is_main() -> bool:
    """Process 0: the one that prints tables and writes result files."""
    return jax.process_index() == 0


def episode_mesh(devices: Sequence[Any] | None = None):
    """A 1-D mesh ('episodes',) over ``devices`` (default: every device of every process)."""
    from jax.sharding import Mesh

    devs = list(jax.devices() if devices is None else devices)
    return Mesh(np.asarray(devs), ("episodes",))


def episode_sharding(mesh):
    """The leading (episode) axis split over all of ``mesh``'s axes; every other axis whole."""
    from jax.sharding import NamedSharding, PartitionSpec

    check_mesh(mesh)
    return NamedSharding(mesh, PartitionSpec(tuple(mesh.axis_names)))


def replicated(mesh):
    from jax.sharding import NamedSharding, PartitionSpec

    return NamedSharding(mesh, PartitionSpec())


def check_mesh(mesh) -> None:
    """A mesh that spans processes must hold a device of every process (each one gathers results)."""
    procs = {d.process_index for d in mesh.devices.flat}
    if len(procs) > 1 or jax.process_index() not in procs:
        missing = sorted(set(range(jax.process_count())) - procs)
        if missing:
            raise ValueError(f"the device mesh holds no device of process(es) {missing}: a mesh spanning "
                             "processes must include devices of every process (e.g. jax.devices())")


def over_episodes(fn, mesh, *, params_per_episode: bool = False, sweep: bool = False):
    """``fn(params, tasks, keys)`` (a batch or sweep rollout) as one jitted ``shard_map`` over ``mesh``:
    every device runs its own slice of episodes to the end in its own ``while_loop``, with no
    collective inside an episode (a jit of the global batch would all-reduce the loop condition
    across devices, hence across processes, at every step). Episodes are independent, so each one's
    result is what it is on one device. Outputs keep the episode axis sharded (axis 1 for a sweep)."""
    from jax.sharding import PartitionSpec

    check_mesh(mesh)
    ep = PartitionSpec(tuple(mesh.axis_names))
    out = PartitionSpec(None, tuple(mesh.axis_names)) if sweep else ep
    inner = jax.shard_map(fn, mesh=mesh, in_specs=(ep if params_per_episode else PartitionSpec(), ep, ep),
                          out_specs=out, check_vma=False)
    return jax.jit(inner)


def put(tree, sharding):
    """Host values (identical on every process) -> global arrays with ``sharding``.

    Each process copies only the slices its own devices hold; on one process this is ``device_put``."""
    if sharding.is_fully_addressable:
        return jax.device_put(tree, sharding)

    def one(x):
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

    return jax.tree_util.tree_map(one, tree)


# How long a process waits at a barrier for the others (seconds). Processes finish a chunk at
# different times (their episodes differ, STEAM's while loops run different trip counts), and a gloo
# collective entered more than ~30 s apart fails ("Gloo context initialization failed: ... GetKeyValue()
# timed out"), so every collective here is preceded by a coordination-service barrier with this
# timeout. A process that *died* is still caught within heartbeat_timeout: the service then fails
# the barrier on every process.
BARRIER_TIMEOUT_S = 24 * 3600
_barriers = itertools.count()


def barrier(tag: str = "collective", timeout_s: float | None = None) -> None:
    """Wait until every process of the job reaches this point (no-op in a single-process run).

    Every process must call it in the same order (ids are numbered per process). ``timeout_s``
    defaults to ``BARRIER_TIMEOUT_S``."""
    if jax.process_count() == 1:
        return
    from jax._src import distributed as _jd

    ms = int(1000 * (BARRIER_TIMEOUT_S if timeout_s is None else timeout_s))
    try:
        _jd.global_state.client.wait_at_barrier(f"steam_jax:{tag}:{next(_barriers)}", min(ms, 2**31 - 1))
    except Exception as e:  # jax's JaxRuntimeError; its text is all we can go on
        raise ProcessFailedError(_failed_process_message(str(e), tag, jax.process_index(), jax.process_count())) from e


class ProcessFailedError(RuntimeError):
    """Another process of the job died or hung (no heartbeats), or a barrier timed out."""


def _failed_process_message(text: str, tag: str, me: int, count: int) -> str:
    # The coordination service says "Task 1 heartbeat timeout" (jax 0.10) or names
    # "/job:jax_worker/replica:0/task:1" (0.7); task I is process I.
    ids = sorted({int(m) for m in re.findall(r"[Tt]ask:? ?(\d+)", text)} - {me})
    who = f"process(es) {ids} of {count}" if ids else "another process"
    why = "stopped sending heartbeats (died or hung)" if "heartbeat" in text else "did not reach the barrier"
    return (f"process {me} of {count}: {who} {why} while this one waited "
            f"at '{tag}'; the job is stopped and no results were written ({text.splitlines()[0][:300]})")


def to_host(tree):
    """Global (or local) arrays -> numpy arrays holding the whole value, on every process.

    Arrays spread over processes are all-gathered (``multihost_utils.process_allgather``): a
    collective every process must enter, in the same order. A ``barrier`` first, so processes that
    reach it minutes apart do not time out inside gloo."""
    if any(isinstance(x, jax.Array) and not x.is_fully_addressable for x in jax.tree_util.tree_leaves(tree)):
        barrier("to_host")

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree_util.tree_map(one, tree)


def digest(obj) -> str:
    """sha256 of a JSON rendering of ``obj`` (sorted keys; non-JSON values by ``repr``)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=repr).encode()).hexdigest()


class JobMismatchError(ValueError):
    """Raised on EVERY process at once (so the job may shut down normally)."""

    collective = True


def check_same(named: dict, what: str = "arguments") -> None:
    """Raise ``JobMismatchError`` on every process unless every value of ``named`` (name -> JSON-able
    value) has the same digest on all processes; the message names the processes and the entries
    that differ. Cheap (all-gathers of a few digests); call it after validation and before any
    compile, so processes started with different settings stop instead of entering mismatched
    collectives."""
    if jax.process_count() == 1:
        return
    from jax.experimental import multihost_utils

    def words(obj):
        return np.frombuffer(bytes.fromhex(digest(obj)), dtype=np.uint32)  # (8,)

    names = sorted(named)
    mine = np.concatenate([words(named), words(names)])
    barrier("check_same")
    every = np.asarray(multihost_utils.process_allgather(mine)).reshape(jax.process_count(), -1)
    differ = [i for i in range(every.shape[0]) if not np.array_equal(every[i], every[0])]
    if not differ:
        return
    which = ""
    if all(np.array_equal(every[i, 8:], every[0, 8:]) for i in differ):  # same names: compare each entry
        per = np.stack([words(named[n]) for n in names])
        allp = np.asarray(multihost_utils.process_allgather(per)).reshape(jax.process_count(), len(names), -1)
        bad = [n for j, n in enumerate(names) if any(not np.array_equal(allp[i, j], allp[0, j]) for i in differ)]
        which = f" in {', '.join(bad)}"
    raise JobMismatchError(f"{what} differ between processes: process(es) {differ} disagree with process 0{which}; "
                           "start every process with the same command")


def broadcast_pairs(pairs: Sequence[tuple[int, int]] | None):
    """Process 0's list of int pairs, on every process (e.g. the episodes a resumed run has done)."""
    if jax.process_count() == 1:
        return [tuple(p) for p in (pairs or [])]
    from jax.experimental import multihost_utils

    arr = np.asarray(list(pairs or []), dtype=np.int32).reshape(-1, 2)
    barrier("broadcast_pairs")
    n = int(multihost_utils.broadcast_one_to_all(np.int32(len(arr) if is_main() else 0)))
    buf = arr if is_main() else np.zeros((n, 2), np.int32)
    if n == 0:
        return []
    out = np.asarray(multihost_utils.broadcast_one_to_all(buf))
    return [tuple(int(v) for v in row) for row in out]


def _pad_leading(tree, size: int):
    """Repeat the last entry of every leaf's leading axis up to ``size`` (as evaluation pads chunks)."""
    def one(x):
        x = np.asarray(x)
        return np.concatenate([x, np.repeat(x[-1:], size - x.shape[0], axis=0)]) if size > x.shape[0] else x

    return jax.tree_util.tree_map(one, tree)


def _mesh_rollout(sweep, env_config, policy, params, tasks, keys, mesh, params_axis=None, **kwargs):
    from steam_jax import runner  # lazy: importing it starts a backend

    mesh = episode_mesh() if mesh is None else mesh
    sharding = episode_sharding(mesh)
    b = int(np.shape(keys)[0])
    size = -(-b // mesh.size) * mesh.size
    tasks, keys = put(_pad_leading((tasks, keys), size), sharding)
    if params_axis == 0:
        params = put(_pad_leading(params, size), sharding)
    else:
        params = put(params, replicated(mesh))
    if sweep:
        fn = lambda p, t, k: runner.sweep_rollout(env_config, policy, p, t, k, **kwargs).metrics  # noqa: E731
    else:
        fn = lambda p, t, k: runner.batch_rollout(env_config, policy, p, t, k, params_axis=params_axis, **kwargs).metrics  # noqa: E731
    fn = over_episodes(fn, mesh, params_per_episode=params_axis == 0, sweep=sweep)
    m = to_host(fn(params, tasks, keys))
    return {k: (v[:, :b] if sweep else v[:b]) for k, v in m.items()}


def batch_rollout(env_config, policy, params, tasks, keys, *, mesh=None, params_axis=None, **kwargs) -> dict:
    """``runner.batch_rollout`` over a mesh that may span processes -> host metrics ``{name: (B,)}``.

    ``tasks``/``keys`` (and per-episode ``params`` with ``params_axis=0``) are host values, identical
    on every process; B is padded to a multiple of the mesh size by repeating the last episode and
    the padding is dropped, so episode b gets exactly ``keys[b]`` whatever the number of processes.
    Compiles on each call (use ``evaluation.evaluate(mesh=...)`` for chunked, cached runs)."""
    return _mesh_rollout(False, env_config, policy, params, tasks, keys, mesh, params_axis, **kwargs)


def sweep_rollout(env_config, policy, params_grid, tasks, keys, *, mesh=None, **kwargs) -> dict:
    """``runner.sweep_rollout`` (params with a leading axis P, replicated) over such a mesh ->
    host metrics ``{name: (P, B)}``."""
    return _mesh_rollout(True, env_config, policy, params_grid, tasks, keys, mesh, None, **kwargs)
