"""A roofline estimate, on paper, of the batched evaluation on one H100, from XLA's cost analysis of the
programs compiled on the CPU and the loop trip counts of a short real run.

    python experiments/bench/steam_roofline.py --cells random64,random20 --episodes 1024 --trip-episodes 8

Arms (those of ``experiments/device/steam_throughput.py``; soft collisions, ``--max-steps`` 128, STEAM
with the paper defaults): greedy, greedy + STEAM, MAPF-GPT-2M (random official-init weights,
``model.init_params``, ``--dtype`` compute, the accelerator's forward chunk of 512 sequences) and
MAPF-GPT-2M + STEAM. Cells: 64 agents on ``steam_speed.make_tasks`` maps, ``random64`` / ``random20``
(64x64 / 20x20, density 0.3) and ``maze64`` (the device script's maps for MAPF-GPT).

XLA's ``cost_analysis()`` counts the body of every while loop once, and the evaluation is loops in
loops (the steps; STEAM's update every 5 steps; in it, the probe BFS layers, the warm-start BFS, the
relaxation iterations and the temporal BFS, each a ``cost2go.staged_while``; the MAPF-GPT forward's
chunks). So, at ``--episodes`` E (compile only):

* the whole program, as XLA counts it (every loop body once);
* the loop bodies that matter, each compiled alone at its real shapes: one batched step (the
  runner's loop body), one batched update (``wrapper._apply_update`` vmapped, whose staged loops
  pool the episodes), every stage buffer of every staged loop (its ``step`` at that buffer size), one
  forward chunk, one layer of the static fields' BFS;

and from a real run of ``--trip-episodes`` episodes on the CPU, with every loop instrumented (a
host callback per iteration): the iterations of each loop, and for each staged loop the number of
live items at each iteration. Those live counts, tiled to E episodes, give the iterations each stage
buffer of the E-episode program runs (its documented rule: stage s runs while more items are alive
than the next stage's buffer holds). MAPF-GPT's trip counts come from a 1-layer, 32-wide random-init
GPT (``--gpt-trip-model``): at random init both sample nearly uniformly, and the 2M forward would
cost the CPU minutes per episode.

Per arm: total FLOP and bytes = sum over loops of body cost x executions. Bytes two ways: XLA's
bytes accessed, and the bytes each kernel of the compiled program touches (``traffic``: a gather
reads the elements it returns, a scatter into a loop carry writes its updates in place, where XLA
counts a gather's whole operand and a scatter's operand twice). Then the compute bound (the
forward's FLOP at the bf16 tensor-core peak, everything else at the FP32 vector peak), the memory
bound (bytes at HBM bandwidth: from 'fused', every stage-loop iteration one kernel that reads and
rewrites its items, to 'touched'; XLA's bytes in brackets) and the latency bound (sequential
loop iterations x the larger of one iteration's fixed cost and its kernels' launches; kernels =
top-level ops of the CPU program, a proxy). The largest bounds the run: episodes/s <= E / max(bounds).
Nothing here is timed; the loops are instrumented by patching ``jax.lax`` and
``cost2go._staged_while`` for the duration of a trace (``Loops``).
"""

from __future__ import annotations

import argparse
import collections
import functools
import sys
from pathlib import Path

import _hlo
import _timing
from steam_speed import make_tasks

CELLS = {"random64": (64, "random"), "random20": (20, "random"), "maze64": (64, "maze")}
ARMS = ("greedy", "greedy + STEAM", "mapf-gpt-2M", "mapf-gpt-2M + STEAM")
AGENTS = 64

# One H100 SXM: bf16 dense tensor-core FLOP/s (the forward's matmuls), FP32 non-tensor FLOP/s (the
# elementwise and integer work of the env and STEAM), HBM bytes/s.
PEAK_DOT, PEAK_VECTOR, HBM = 990e12, 67e12, 3.35e12
# Latency of one XLA while-loop iteration on a GPU (the predicate goes to the host, the next body is
# launched) and of one kernel launch: (low, high) seconds.
T_LOOP, T_KERNEL = (5e-6, 10e-6), (1e-6, 3e-6)
# the accelerator's MAPF-GPT forward chunk (model.resolve_chunk_size on a GPU)
GPT_CHUNK = 512
GPT_TRIP_MODEL = {"n_layer": 1, "n_head": 1, "n_embd": 32}

_PKG = None  # steam_jax's folder, set on first use
_HELPERS = {"staged_while", "_staged_while", "run", "pooled", "fold", "_bfs_planes_staged", "<lambda>", "counted"}
_NOT_KERNELS = {"parameter", "constant", "tuple", "get-tuple-element", "bitcast", "after-all", "opt-barrier",
                "add-dependency", "partition-id", "replica-id"}


def _chain(frame, depth: int = 3) -> str:
    """'cost2go.f < spatial.g < ...': the innermost ``depth`` steam_jax functions from ``frame`` outwards."""
    global _PKG
    if _PKG is None:
        import steam_jax

        _PKG = str(Path(steam_jax.__file__).parent)
    names = []
    while frame is not None and len(names) < depth:
        code = frame.f_code
        if code.co_filename.startswith(_PKG) and code.co_name not in _HELPERS:
            names.append(f"{Path(code.co_filename).stem}.{code.co_name}")
        frame = frame.f_back
    return " < ".join(names) or "?"


class Loops:
    """While active, every ``lax.while_loop`` / ``scan`` / ``map`` / ``fori_loop`` and every
    ``cost2go.staged_while`` stage loop of a traced program is instrumented (``mode='count'``: host
    callbacks count iterations and executions, and a staged loop's live items per iteration) or
    recorded (``mode='capture'``: each staged loop's step, operand shapes and stage buffer sizes).

    A loop is named by the steam_jax functions that called it (``_chain``); a staged loop by the
    functions that called ``staged_while`` the first time its ``step`` was seen (its pooled form runs
    later, from the vmap machinery). jax's caches are cleared on entry and exit, so no instrumented
    trace leaks into another program."""

    def __init__(self, mode: str):
        if mode not in ("count", "capture"):
            raise ValueError(f"mode must be 'count' or 'capture', got {mode!r}")
        self.mode = mode
        self.names, self._ids = [], {}
        self.iterations = collections.Counter()  # loop name -> iterations (a batched loop's, not per episode)
        self.executions = collections.Counter()
        self.staged = collections.defaultdict(list)  # name -> [(buffer, alive, iteration)] in execution order
        self.sites = {}  # capture: name -> {"step", "avals", "sizes"}
        self._step_names = {}
        self._open = None  # capture: the site whose stage loops are being traced

    def _id(self, name: str) -> int:
        if name not in self._ids:
            self._ids[name] = len(self.names)
            self.names.append(name)
        return self._ids[name]

    # -- host callbacks (count mode) --
    def _tick(self, lid):
        self.iterations[self.names[lid]] += 1

    def _ran(self, lid):
        self.executions[self.names[lid]] += 1

    def _tick_staged(self, lid, buffer, alive, it):
        self.staged[self.names[lid]].append((buffer, int(alive), int(it)))

    def __enter__(self):
        import jax
        from jax import lax

        from steam_jax import cost2go

        jax.clear_caches()
        self._saved = {"while_loop": lax.while_loop, "scan": lax.scan, "map": lax.map, "fori_loop": lax.fori_loop}
        self._saved_staged = cost2go._staged_while
        orig = dict(self._saved)
        loops = self

        def generic(kind, wrap_at, call):
            def patched(*args, **kwargs):
                caller = sys._getframe(1)
                if caller.f_code.co_name == "run" and caller.f_code.co_filename.endswith("cost2go.py"):
                    if loops.mode == "capture" and loops._open is not None:  # a stage loop: its buffer size
                        loops.sites[loops._open]["sizes"].append(int(args[2][1].shape[0]))  # (items, alive, shared)
                    return call(*args, **kwargs)
                if loops.mode != "count":
                    return call(*args, **kwargs)
                lid = loops._id(f"{kind}: {_chain(caller)}")
                args = list(args)
                fn = args[wrap_at]

                def counted(*a, fn=fn):
                    jax.debug.callback(functools.partial(loops._tick, lid))
                    return fn(*a)

                args[wrap_at] = counted
                out = call(*args, **kwargs)
                jax.debug.callback(functools.partial(loops._ran, lid))
                return out
            return patched

        lax.while_loop = generic("while_loop", 1, orig["while_loop"])
        lax.scan = generic("scan", 0, orig["scan"])
        lax.map = generic("map", 0, orig["map"])
        lax.fori_loop = generic("fori_loop", 2, orig["fori_loop"])

        def staged(step, items, alive, shared, shrink, stages):
            name = loops._step_names.setdefault(id(step), "staged: " + _chain(sys._getframe(1)))
            if loops.mode == "capture":
                avals = jax.tree.map(lambda x: jax.ShapeDtypeStruct(jax.numpy.shape(x), jax.numpy.result_type(x)),
                                     (items, alive, shared))
                best = loops.sites.get(name)
                if best is None or alive.shape[0] > best["avals"][1].shape[0]:  # the pooled form is the largest
                    loops.sites[name] = {"step": step, "avals": avals, "sizes": []}
                    loops._open = name
                else:
                    loops._open = None
                try:
                    return loops._saved_staged(step, items, alive, shared, shrink, stages)
                finally:
                    loops._open = None
            lid = loops._id(name)

            def counted(items, alive, sh):
                s, it = sh
                jax.debug.callback(functools.partial(loops._tick_staged, lid, alive.shape[0]),
                                   jax.numpy.sum(alive, dtype=jax.numpy.int32), it)
                items, alive, s = step(items, alive, s)
                return items, alive, (s, it + 1)

            items, alive, (shared, _) = loops._saved_staged(counted, items, alive, (shared, jax.numpy.int32(0)),
                                                            shrink, stages)
            return items, alive, shared

        cost2go._staged_while = staged
        return self

    def __exit__(self, *exc):
        import jax
        from jax import lax

        from steam_jax import cost2go

        for k, v in self._saved.items():
            setattr(lax, k, v)
        cost2go._staged_while = self._saved_staged
        jax.clear_caches()
        return False

    def invocations(self, name: str) -> list[list[int]]:
        """A staged loop's executions, each as its live items before every iteration (count mode)."""
        out = []
        for _, alive, it in self.staged[name]:
            if it == 0:
                out.append([])
            out[-1].append(alive)
        return out


def stage_iterations(alive: list[int], sizes: list[int]) -> list[int]:
    """Iterations each stage buffer runs, for one staged loop whose live items before each iteration
    are ``alive`` (non-increasing) and whose stage buffers hold ``sizes`` items (``staged_while``: stage s
    runs while more than ``sizes[s + 1]`` are alive, the last until none is)."""
    if any(b > a for a, b in zip(alive, alive[1:])):
        raise ValueError("live items must not increase from one iteration to the next")
    if not sizes or any(b > a for a, b in zip(sizes, sizes[1:])):
        raise ValueError(f"stage sizes must be a non-empty non-increasing list, got {sizes}")
    if alive and alive[0] > sizes[0]:
        raise ValueError(f"{alive[0]} live items exceed the first buffer of {sizes[0]}")
    stops = list(sizes[1:]) + [0]
    out, s = [0] * len(sizes), 0
    for n in alive:
        while n <= stops[s]:
            s += 1
        out[s] += 1
    return out


_SAME_SHAPE = {"add", "subtract", "multiply", "divide", "maximum", "minimum", "and", "or", "xor", "not", "negate",
               "select", "compare", "convert", "exponential", "log", "sqrt", "rsqrt", "abs", "sign", "floor", "ceil",
               "shift-left", "shift-right-logical", "shift-right-arithmetic", "clamp", "remainder", "power", "tanh",
               "popcnt", "is-finite", "bitcast", "reshape", "copy", "bitcast-convert", "round-nearest-even"}


def _kernel_io(instrs: list) -> int:
    """Bytes one kernel moves: the parts of its operands it reads and the output it writes. ``instrs``:
    its fused computation in order, root last (a lone op: its operands as parameters, then itself). A
    gather or dynamic slice reads only the elements it returns, through the same-shape ops that feed
    it; a scatter or dynamic update of a parameter writes its updates in place (the operand is neither
    read nor copied); a scatter into an array made in the kernel writes that array too."""
    by_name = {x[0]: x for x in instrs}
    size = {x[0]: x[2] for x in instrs}
    need = collections.defaultdict(float)  # name -> bytes of its value that are read
    root = instrs[-1][0]

    def source(name):  # through bitcasts
        while by_name.get(name, (0, ""))[1] == "bitcast":
            name = by_name[name][3][0]
        return name

    outputs = set(by_name[root][3]) if by_name[root][1] == "tuple" else {root}
    written = 0.0
    for name, op, out, operands, _ in reversed(instrs):
        if op == "tuple" and name == root:
            for o in operands:
                need[o] += size.get(o, 0)
                if by_name.get(o, (0, ""))[1] not in ("scatter", "dynamic-update-slice"):
                    written += size.get(o, 0)
            continue
        if name == root:
            need[name] = out
        frac = min(1.0, need[name] / out) if out else 0.0
        if frac == 0.0 or op == "parameter":
            continue
        if op in ("scatter", "dynamic-update-slice"):
            upd = operands[2] if op == "scatter" else operands[1]
            written += size.get(upd, 0) if name in outputs else 0
            base = source(operands[0])
            if by_name.get(base, (0, ""))[1] != "parameter":  # not in place: the array is made first
                need[operands[0]] += size.get(operands[0], 0)
                written += out if name in outputs else 0
            for o in operands[1:]:
                need[o] += size.get(o, 0)
            continue
        if name == root:
            written += out
        for i, o in enumerate(operands):  # gathers of one array add up; other uses read the same elements
            if op in ("gather", "dynamic-slice") and i == 0:
                need[o] += frac * out
            elif op in _SAME_SHAPE or op == "broadcast":
                need[o] = max(need[o], frac * size.get(o, 0))
            else:
                need[o] = max(need[o], size.get(o, 0))
    read = sum(min(need[n], size[n]) for n, x in by_name.items() if x[1] == "parameter")
    return int(read + written)


def traffic(compiled) -> tuple[int, int]:
    """(bytes, kernels) of a compiled program, every loop body once: each top-level op of the entry,
    loop bodies and conditions is one kernel, reading the parts of its operands it touches and writing
    its output (``_kernel_io``); kernels counts the entry's alone (a loop's iterations are counted
    apart). XLA's own bytes accessed count a gather's whole operand and a scatter's operand twice,
    which a GPU, gathering the elements it needs and scattering in place, does not move."""
    parsed, entry = _hlo.parse(compiled.as_text())
    comps = {c: [(x.name, x.op, _hlo.shape_bytes(x.shape), x.operands, x.attrs) for x in instrs]
             for c, instrs in parsed.items()}
    skip = _NOT_KERNELS | {"while", "conditional", "call"}

    def walk(name: str) -> tuple[int, int]:
        total, count = 0, 0
        size = {x[0]: x[2] for x in comps[name]}
        for iname, op, out, operands, attrs in comps[name]:
            if op in ("while", "conditional", "call"):  # the computations it runs, each once
                keys = ("to_apply",) if op == "call" else ("body", "condition", "branch_computations",
                                                           "true_computation", "false_computation")
                total += sum(walk(c)[0] for k in keys for c in _hlo.called(attrs, k))
            if op in skip:
                continue
            count += 1
            if op == "fusion":
                total += _kernel_io(comps[_hlo.called(attrs, "calls")[0]])
            else:
                lone = {o: (o, "parameter", size.get(o, 0), [], "") for o in operands}
                total += _kernel_io([*lone.values(), (iname, op, out, operands, attrs)])
        return total, count

    return walk(entry)


def cost(fn, *args) -> dict:
    """XLA's cost analysis (every loop body once) of ``jit(fn)`` compiled for ``args`` (arrays or
    ShapeDtypeStructs), and its top-level op count."""
    import jax

    compiled = jax.jit(fn).lower(*args).compile()
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    touched, kernels = traffic(compiled)
    return {"flops": float(ca.get("flops", 0.0)), "bytes": float(ca.get("bytes accessed", 0.0)),
            "touched": float(touched), "fused": float(touched), "kernels": kernels}


def _sds(tree, e: int | None = None):
    """ShapeDtypeStructs of ``tree``'s leaves, the leading axis set to ``e`` when given."""
    import jax
    import jax.numpy as jnp

    def one(x):
        shape = tuple(jnp.shape(x))
        return jax.ShapeDtypeStruct(shape if e is None else (e,) + shape[1:], jnp.result_type(x))

    return jax.tree.map(one, tree)


def make_policy(arm: str, a, trip: bool):
    """The arm's policy: ``trip`` builds the small GPT of the trip-count run instead of the 2M."""
    import jax

    from steam_jax.policies.greedy import make_greedy_policy
    from steam_jax.policies.mapf_gpt.model import get_config, init_params
    from steam_jax.policies.mapf_gpt.policy import make_mapf_gpt_policy
    from steam_jax.steam import SteamConfig, wrap

    if arm.startswith("greedy"):
        inner = make_greedy_policy()
    else:
        cfg = get_config(a.gpt_trip_model if trip else "2M")
        inner = make_mapf_gpt_policy(cfg, init_params(cfg, jax.random.PRNGKey(0)), chunk_size=GPT_CHUNK,
                                     dtype="float32" if trip else a.dtype)
    return wrap(inner, SteamConfig(episode_steps=a.max_steps, **_timing.STEAM_WORK)) if arm.endswith("STEAM") else inner


def trip_counts(arm: str, tasks, a) -> Loops:
    """Run the arm on ``tasks`` (a small batch) with every loop counted."""
    import jax

    from steam_jax import runner
    from steam_jax.env import EnvConfig

    policy = make_policy(arm, a, trip=True)
    cfg = EnvConfig("soft", "nothing", a.max_steps, 5)
    keys = jax.random.split(jax.random.PRNGKey(0), a.trip_episodes)
    with Loops("count") as loops:
        out = jax.jit(lambda p, t, k: runner.batch_rollout(cfg, policy, p, t, k).metrics)(policy.params, tasks, keys)
        jax.block_until_ready(out)
        jax.effects_barrier()
    return loops


def body_costs(arm: str, tasks, a) -> dict:
    """XLA's cost of the arm's program and of its loop bodies at E = ``a.episodes`` (compile only)."""
    import jax
    import jax.numpy as jnp

    from steam_jax import cost2go, runner
    from steam_jax.env import EnvConfig
    from steam_jax.policies.base import resolve_action_mode
    from steam_jax.policies.mapf_gpt.model import get_config, init_params, make_batched_forward
    from steam_jax.steam.wrapper import _apply_update

    e = a.episodes
    policy = make_policy(arm, a, trip=False)
    cfg = EnvConfig("soft", "nothing", a.max_steps, 5)
    tb, keys = _sds(tasks, e), jax.ShapeDtypeStruct((e, 2), jnp.uint32)
    params = policy.params
    out = {"program": cost(lambda p, t, k: runner.batch_rollout(cfg, policy, p, t, k).metrics, params, tb, keys)}
    ep = runner._Episode(cfg, policy, (), (), resolve_action_mode(policy, None), 1.0, False, None, ())
    carry = jax.eval_shape(jax.vmap(ep.init, in_axes=(None, 0, 0)), params, tb, keys)
    step = jax.vmap(ep.step, in_axes=(None, 0))

    def body(p, c):  # the loop body of runner._batched_episodes: a step, finished episodes kept
        new, done = step(p, c), c.env_state.done
        return jax.tree.map(lambda n, o: jnp.where(done.reshape(done.shape + (1,) * (n.ndim - 1)), o, n), new, c)

    out["step"] = cost(body, params, carry)
    # one layer of the static fields' BFS (runner init, one field per agent): the staged step at E*N fields
    with Loops("capture") as loops:
        cost(jax.vmap(lambda o, g: cost2go.bfs_fields(o, g, active=jnp.ones(g.shape[:1], bool))),
             carry.env_state.obstacles, carry.env_state.goals)
    site = next(iter(loops.sites.values()))
    out["bfs_layer"] = stage_cost(site["step"], site["avals"])
    if arm.startswith("mapf-gpt"):
        gcfg = get_config("2M")
        fwd = make_batched_forward(gcfg, chunk_size=GPT_CHUNK, dtype=a.dtype)
        out["chunk"] = cost(fwd, init_params(gcfg, jax.random.PRNGKey(0)),
                            jax.ShapeDtypeStruct((GPT_CHUNK, 256), jnp.int32))
        out["chunks_per_step"] = -(-e * AGENTS // GPT_CHUNK)
    if arm.endswith("STEAM"):
        obs = jax.eval_shape(jax.vmap(runner.observation), carry.env_state, carry.fields, carry.last_actions)
        upd = jax.vmap(lambda st, o, sp: _apply_update(policy.config, sp, st, o), in_axes=(0, 0, None))
        with Loops("capture") as loops:
            out["update"] = cost(upd, carry.policy_state, obs, params["steam"])
        out["sites"] = {}
        for name, s in loops.sites.items():
            stages = []
            for size in s["sizes"]:
                avals = _sds(s["avals"][:2], size) + (s["avals"][2],)
                stages.append({"size": size, **stage_cost(s["step"], avals)})
            out["sites"][name] = stages
    return out


def stage_cost(step, avals) -> dict:
    """``cost`` of one iteration of a stage loop; ``fused`` there is the least a GPU kernel doing the
    whole iteration moves: the carried items read once and written once (XLA:CPU splits a BFS layer
    into about ten kernels that re-read the shifted frontier)."""
    import jax

    c = cost(lambda *x: _stage_body(step, *x), *avals)
    carry = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(avals[:2]))
    return {**c, "fused": min(c["touched"], 2.0 * carry)}


def _stage_body(step, items, alive, shared):
    """One iteration of a stage loop: its condition (the live count) and its step."""
    import jax.numpy as jnp

    return jnp.sum(alive, dtype=jnp.int32), step(items, alive, shared)


# XLA's FLOP and bytes accessed; the bytes the compiled kernels touch (``traffic``); the same with every
# stage-loop iteration one kernel (``stage_cost``)
KEYS = ("flops", "bytes", "touched", "fused")


def combine(arm: str, c: dict, trips: Loops, a) -> dict:
    """Totals by part and the three bounds of one arm, from its body costs and trip counts."""
    scale = a.episodes // a.trip_episodes
    it = trips.iterations
    rollout = sum(v for k, v in it.items() if "runner._batched_episodes" in k)
    updates = sum(v for k, v in it.items() if "ops.at_most_once" in k)
    init_bfs = sum(v for k, v in it.items() if "cost2go._bfs_planes" in k and "distance_fields" in k)
    chunks = c.get("chunks_per_step", 0)
    zero = dict.fromkeys(KEYS, 0.0)
    upd, chunk = c.get("update", zero), c.get("chunk", zero)
    parts = {"init + finish": {k: c["program"][k] - c["step"][k] for k in KEYS},
             "static-field BFS": {k: max(init_bfs - 1, 0) * c["bfs_layer"][k] for k in KEYS},
             "steps": {k: rollout * (c["step"][k] - upd[k] - chunk[k]) for k in KEYS}}
    lat = [0.0, 0.0]

    def add_latency(n, kernels):
        for i in (0, 1):
            lat[i] += n * max(T_LOOP[i], kernels * T_KERNEL[i])

    add_latency(rollout, c["step"]["kernels"])
    if chunks:
        parts["forward"] = {k: rollout * chunks * chunk[k] for k in KEYS}
        add_latency(rollout * chunks, chunk["kernels"])
    sites = []
    if "update" in c:
        once = {k: sum(s[k] for st in c["sites"].values() for s in st) for k in KEYS}
        parts["update outside its loops"] = {k: updates * (upd[k] - once[k]) for k in KEYS}
        parts["update outside its loops"]["fused"] = parts["update outside its loops"]["touched"]  # no stage loop
        parts["staged loops"] = dict(zero)
        add_latency(updates, upd["kernels"])
        for name, stages in c["sites"].items():
            runs = trips.invocations(name)
            per_stage = [0] * len(stages)
            for alive in runs:
                for s, n in enumerate(stage_iterations([x * scale for x in alive], [st["size"] for st in stages])):
                    per_stage[s] += n
            work = {k: sum(n * st[k] for n, st in zip(per_stage, stages)) for k in KEYS}
            for k in KEYS:
                parts["staged loops"][k] += work[k]
            for n, st in zip(per_stage, stages):
                add_latency(n, st["kernels"])
            seq = sum(len(r) for r in runs)
            sites.append({"site": name, "executions": len(runs), "iterations": seq, "per_stage": per_stage,
                          **work, "unstaged": seq * stages[0]["touched"]})  # every iteration on the full buffer
    counted = ("runner._batched_episodes", "ops.at_most_once", "model._forward_chunked")
    other = sum(v for k, v in it.items() if not any(s in k for s in counted))
    add_latency(other, 0)  # the small loops: env conflicts, vertex cover, path prediction, static-field BFS
    tot = {k: sum(p[k] for p in parts.values()) for k in KEYS}
    dot = parts["forward"]["flops"] if chunks else 0.0
    compute = dot / PEAK_DOT + (tot["flops"] - dot) / PEAK_VECTOR
    memory = (tot["fused"] / HBM, tot["touched"] / HBM)
    ends = [{"compute": compute, "memory": m, "latency": x} for m, x in zip(memory, lat)]  # the low and high ends
    bound = [max(e, key=e.get) for e in ends]
    worst = [max(e.values()) for e in ends]
    return {"arm": arm, "rollout": rollout, "updates": updates, "init_bfs": init_bfs, "other": other,
            "sequential": rollout * (1 + chunks) + updates + other + sum(s["iterations"] for s in sites),
            **tot, "t_compute": compute, "t_memory": memory, "t_memory_xla": tot["bytes"] / HBM,
            "t_latency": tuple(lat), "bound": bound[0] if bound[0] == bound[1] else f"{bound[0]} to {bound[1]}",
            "episodes_per_s": (a.episodes / worst[1], a.episodes / worst[0]), "sites": sites, "loops": dict(it),
            "parts": parts, "kernels": {k: c[k]["kernels"] for k in ("step", "update", "chunk") if k in c}}


def _g(x: float) -> str:
    return f"{x / 1e9:,.0f}" if x >= 1e10 else f"{x / 1e9:,.1f}"


def _ms(x: float) -> str:
    return f"{x * 1e3:,.1f}"


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", default="random64,random20", help="comma-separated, of " + ", ".join(CELLS))
    ap.add_argument("--arms", default=",".join(ARMS), help=f"comma-separated subset of {ARMS}")
    ap.add_argument("--episodes", type=int, default=1024, help="E of the estimate (compile only)")
    ap.add_argument("--trip-episodes", type=int, default=8, help="episodes of the trip-count run on the CPU")
    ap.add_argument("--max-steps", type=int, default=128)
    ap.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float32"], help="MAPF-GPT-2M compute dtype")
    ap.add_argument("--gpt-trip-model", default=",".join(f"{k}={v}" for k, v in GPT_TRIP_MODEL.items()),
                    help="GPT shape of the trip-count run, 'n_layer=..,n_head=..,n_embd=..' or '2M' (default %(default)s)")
    a = ap.parse_args(argv)
    a.cells = [c for c in a.cells.split(",") if c]
    a.arms = [x.strip() for x in a.arms.split(",") if x.strip()]
    bad_cells = [c for c in a.cells if c not in CELLS]
    bad_arms = [x for x in a.arms if x not in ARMS]
    if bad_cells or not a.cells:
        ap.error(f"unknown cells {bad_cells}; expected some of {sorted(CELLS)}")
    if bad_arms or not a.arms:
        ap.error(f"unknown arms {bad_arms}; choose from {ARMS}")
    for name in ("episodes", "trip_episodes", "max_steps"):
        if getattr(a, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1")
    if a.episodes % a.trip_episodes:
        ap.error(f"--episodes {a.episodes} must be a multiple of --trip-episodes {a.trip_episodes} (the live "
                 "items are tiled)")
    if a.gpt_trip_model != "2M":
        try:
            a.gpt_trip_model = {k: int(v) for k, v in (kv.split("=") for kv in a.gpt_trip_model.split(","))}
        except ValueError:
            ap.error(f"--gpt-trip-model takes '2M' or 'n_layer=1,n_head=1,n_embd=32', got {a.gpt_trip_model!r}")
        if set(a.gpt_trip_model) != set(GPT_TRIP_MODEL) or min(a.gpt_trip_model.values()) < 1:
            ap.error(f"--gpt-trip-model needs positive {sorted(GPT_TRIP_MODEL)}, got {a.gpt_trip_model}")
    return a


def main(argv=None) -> int:
    a = parse_args(argv)
    from steam_jax import report

    print(_timing.provenance("steam_roofline", f"estimate at {a.episodes} episodes x {AGENTS} agents, {a.max_steps} "
                             f"steps; trip counts from {a.trip_episodes} episodes; MAPF-GPT-2M {a.dtype}, chunk "
                             f"{GPT_CHUNK}; H100: {PEAK_DOT / 1e12:.0f} TFLOP/s bf16 dot, {PEAK_VECTOR / 1e12:.0f} "
                             f"TFLOP/s fp32 vector, {HBM / 1e12:.2f} TB/s, {T_LOOP[0] * 1e6:.0f}-{T_LOOP[1] * 1e6:.0f} "
                             f"us per loop iteration, {T_KERNEL[0] * 1e6:.0f}-{T_KERNEL[1] * 1e6:.0f} us per kernel"),
          flush=True)
    rows, site_rows = [], []
    for cell in a.cells:
        size, kind = CELLS[cell]
        tasks = make_tasks(a.trip_episodes, size, AGENTS, kind)
        for arm in a.arms:
            trips = trip_counts(arm, tasks, a)
            c = body_costs(arm, tasks, a)
            r = combine(arm, c, trips, a)
            rows.append([cell, arm, f"{_g(c['program']['flops'])} / {_g(c['program']['bytes'])}",
                         f"{_g(r['flops'])} / {_g(r['bytes'])} / {_g(r['touched'])} / {_g(r['fused'])}",
                         f"{r['sequential']:,}", _ms(r["t_compute"]),
                         f"{_ms(r['t_memory'][0])}-{_ms(r['t_memory'][1])} ({_ms(r['t_memory_xla'])})",
                         f"{_ms(r['t_latency'][0])}-{_ms(r['t_latency'][1])}", r["bound"],
                         f"{r['episodes_per_s'][0]:,.0f}-{r['episodes_per_s'][1]:,.0f}"])
            print("| " + " | ".join(map(str, rows[-1])) + " |", flush=True)
            for s in r["sites"]:
                site_rows.append([cell, arm, s["site"].removeprefix("staged: "), s["executions"], f"{s['iterations']:,}",
                                  "/".join(map(str, s["per_stage"])),
                                  f"{_g(s['fused'])}-{_g(s['touched'])} ({_g(s['bytes'])})", _g(s["unstaged"]),
                                  f"{_ms(s['fused'] / HBM)}-{_ms(s['touched'] / HBM)}"])
            other = {k: v for k, v in r["loops"].items() if not any(x in k for x in ("at_most_once", "_batched"))}
            print(f"# {cell} / {arm}: rollout iterations {r['rollout']}, updates {r['updates']}, static-field BFS "
                  f"layers {r['init_bfs']}, other loop iterations {dict(sorted(other.items()))}; top-level ops per "
                  f"body {r['kernels']}; GB fused-touched (XLA) by part: " + ", ".join(
                      f"{k} {_g(v['fused'])}-{_g(v['touched'])} ({_g(v['bytes'])})" for k, v in r["parts"].items()),
                  flush=True)
            if "sites" in c:
                print(f"# stage buffers at {a.episodes} episodes: " + "; ".join(
                    f"{n.split(' < ')[0]} {[s['size'] for s in st]}" for n, st in c["sites"].items()), flush=True)
    print(f"\n## Bounds of one batched evaluation ({a.episodes} episodes, {a.max_steps} steps) on one H100")
    print(report.markdown_table(
        ["cell", "arm", "XLA, loops once: GFLOP / GB", "loops counted: GFLOP / GB XLA / touched / fused",
         "sequential loop iterations", "compute ms", "memory ms, fused-touched (XLA)", "latency ms", "bound",
         "episodes/s"], rows))
    if site_rows:
        print(f"\n## STEAM's staged loops, per evaluation of {a.episodes} episodes")
        print(report.markdown_table(
            ["cell", "arm", "loop", "executions", "sequential iterations", "iterations per stage buffer",
             "GB fused-touched (XLA)", "GB touched unstaged", "memory ms"], site_rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
