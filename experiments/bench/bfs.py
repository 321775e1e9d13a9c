"""Batched BFS cost-to-go: the bit-packed wavefront (``cost2go.bfs_fields``) against the dense one it
replaced (a bool frontier and a float32 distance array, reproduced below as the baseline), in the
same run, on the same tasks (the baseline of the ratios).

Two shapes of work, both vmapped over E episodes and jitted:

* ``goals``: N unbounded fields per episode (``distance_fields`` from the goals: every reset, every
  lifelong goal change, the greedy policy, PRIMAL2's observation);
* ``probes``: K fields cut at a small depth (STEAM's temporal probes, ``bounded_distance_fields``).

Maps: ``maps.random_map(seed=e, size, size, density 0.3)`` for episode e, sources drawn on free cells.
Both implementations' outputs are compared (must be equal) before timing. Prints the median wall
and CPU seconds of ``--repeats`` interleaved rounds (``_timing.measure``) and the ratios dense / packed.

    python experiments/bench/bfs.py --sizes 20,64 --episodes 256 --sources 64

``--eager``: instead, the first call *outside* jit of ``cost2go.bfs_fields`` (a jitted function: one
program per new shape) against its unjitted body (``__wrapped__``: XLA compiles each array operation
at each new shape), on one episode per size, every arm at a shape it has not seen.

    python experiments/bench/bfs.py --eager --sizes 12,37,70 --sources 8
"""

from __future__ import annotations

import argparse
import datetime
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

import _timing
from steam_jax import cost2go, maps


def dense_bfs(obstacles, sources, max_depth=None):
    """The previous implementation: one dilation of a bool (N, H, W) frontier per layer, distances
    written into a float32 array."""
    free = ~obstacles
    n = sources.shape[0]
    front = jnp.zeros((n,) + obstacles.shape, bool).at[jnp.arange(n), sources[:, 0], sources[:, 1]].set(True)
    front = front & free[None]
    dist = jnp.where(front, 0.0, jnp.inf).astype(jnp.float32)

    def layer(k, dist, front, visited):
        sh = cost2go._shift
        dil = sh(front, -1, 0, False) | sh(front, 1, 0, False) | sh(front, 0, -1, False) | sh(front, 0, 1, False)
        nf = dil & free[None] & ~visited
        return jnp.where(nf, (k + 1).astype(jnp.float32), dist), nf, visited | nf

    if max_depth is None:
        def body(c):
            k, dist, front, visited = c
            return (k + 1, *layer(k, dist, front, visited))

        return lax.while_loop(lambda c: jnp.any(c[2]), body, (jnp.int32(0), dist, front, front))[1]
    return lax.fori_loop(0, max_depth, lambda k, c: layer(k, *c), (dist, front, front))[0]


def tasks(size, episodes, sources, seed=0):
    rng = np.random.default_rng(seed)
    obst = np.stack([maps.parse_map(maps.random_map(e, size, size, 0.3)).obstacles for e in range(episodes)]).astype(bool)
    src = np.zeros((episodes, sources, 2), np.int32)
    for e in range(episodes):
        free = np.argwhere(~obst[e])
        src[e] = free[rng.choice(len(free), size=sources, replace=len(free) < sources)]
    return jnp.asarray(obst), jnp.asarray(src)


def eager_first_calls(sizes, sources):
    """First call outside jit, unjitted body against the jitted function, one new shape per call."""
    print(_timing.provenance("bfs --eager", f"one episode per size, fields={sources}, first calls"))
    print("| size | unjitted first call s | jitted first call s | ratio |")
    print("|---|---|---|---|")
    for size in sizes:
        obst, src = tasks(size, 2, sources)  # episode 0 for the unjitted arm, 1 (the same shape) for the jitted
        un, _ = _timing.call_once(lambda: cost2go.bfs_fields.__wrapped__(obst[0], src[0]))
        jt, _ = _timing.call_once(lambda: cost2go.bfs_fields(obst[1], src[1]))
        np.testing.assert_array_equal(np.asarray(cost2go.bfs_fields.__wrapped__(obst[1], src[1])),
                                      np.asarray(cost2go.bfs_fields(obst[1], src[1])))
        print(f"| {size}x{size} | {un:.2f} | {jt:.2f} | {_timing.ratio(un, jt)} |", flush=True)
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="20,64")
    # defaults filled in after parsing, so --eager can tell which options were given
    defaults = {"episodes": 256, "probe_depth": 12, "repeats": 3}
    ap.add_argument("--episodes", type=int, default=None, help=f"(default {defaults['episodes']})")
    ap.add_argument("--sources", type=int, default=64, help="fields per episode (N agents, or K probes)")
    ap.add_argument("--probe-depth", type=int, default=None,
                    help=f"depth of the bounded 'probes' work (default {defaults['probe_depth']})")
    ap.add_argument("--repeats", type=int, default=None, help=f"(default {defaults['repeats']})")
    ap.add_argument("--out", default=None, help="JSON of the rows")
    ap.add_argument("--eager", action="store_true", help="time first calls outside jit instead (see above)")
    a = ap.parse_args(argv)
    unused = [f for f, v in (("--episodes", a.episodes), ("--probe-depth", a.probe_depth), ("--repeats", a.repeats),
                             ("--out", a.out)) if v is not None]
    if a.eager and unused:
        ap.error(f"--eager times one first call per size with --sizes and --sources only; it takes no {', '.join(unused)}")
    for k, v in defaults.items():
        if getattr(a, k) is None:
            setattr(a, k, v)
    sizes = [int(s) for s in a.sizes.split(",")]
    if a.episodes < 1 or a.sources < 1 or a.repeats < 1 or a.probe_depth < 0 or min(sizes) < 2:
        ap.error("--episodes, --sources, --repeats >= 1, --probe-depth >= 0 and every size >= 2")
    if a.out and os.path.exists(a.out):
        ap.error(f"--out {a.out} exists; remove it or name another file")
    if a.eager:
        return eager_first_calls(sizes, a.sources)
    print(_timing.provenance("bfs", f"E={a.episodes}, fields/episode={a.sources}, {a.repeats} rounds"))
    print("| work | size | dense wall s | packed wall s | wall ratio | dense CPU s | packed CPU s | CPU ratio |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for size in sizes:
        obst, src = tasks(size, a.episodes, a.sources)
        for work, depth in (("goals", None), ("probes", a.probe_depth)):
            d = jax.jit(jax.vmap(lambda o, s: dense_bfs(o, s, depth)))
            p = jax.jit(jax.vmap(lambda o, s: cost2go.bfs_fields(o, s, depth)))
            np.testing.assert_array_equal(np.asarray(d(obst, src)), np.asarray(p(obst, src)))
            t = _timing.measure({"dense": lambda: d(obst, src), "packed": lambda: p(obst, src)}, a.repeats)
            (dw, dc), (pw, pc) = (t["dense"].wall, t["dense"].cpu), (t["packed"].wall, t["packed"].cpu)
            row = dict(work=work, size=size, episodes=a.episodes, sources=a.sources, depth=depth, dense_wall_s=dw,
                       packed_wall_s=pw, dense_cpu_s=dc, packed_cpu_s=pc)
            rows.append(row)
            print(f"| {work} | {size}x{size} | {dw:.3f} | {pw:.3f} | {dw / pw:.2f} | {dc:.3f} | {pc:.3f} | {dc / pc:.2f} |",
                  flush=True)
    if a.out:
        tmp = a.out + ".part"
        with open(tmp, "w") as f:
            json.dump(dict(argv=argv, rows=rows, date=datetime.datetime.now(datetime.timezone.utc).isoformat()), f, indent=1)
        os.replace(tmp, a.out)


if __name__ == "__main__":
    main()
