"""Where the test suite's time goes: a pytest plugin that books JAX's compile events to each test.

The suite is compile-bound, so its wall time is spent in three stages JAX reports through
``jax.monitoring``: tracing (Python -> jaxpr), lowering (jaxpr -> StableHLO) and XLA's backend
compile. The plugin adds each event's seconds to the test running at the time (the events fire
synchronously in the test's thread) and splits the backend compiles into *tiny* ones (under 0.1 s:
almost always a single array operation run outside jit, which XLA compiles once per new shape) and
the rest. Each pytest process writes ``OUT.<worker>.jsonl``: one row per test.

    # a cold cache, or the compiles are cache hits; the README's command with the plugin
    JAX_COMPILATION_CACHE_DIR=$(mktemp -d) PYTHONPATH=experiments/bench SUITE_COMPILE_OUT=suite \\
        python -m pytest -q -n 2 --dist loadscope -m "not slow" -p suite_compile
    python experiments/bench/suite_compile.py suite          # per worker, per module, slowest tests

Compiles inside subprocesses that tests start (the CLI and multi-process tests) are not seen.
"""

from __future__ import annotations

import collections
import glob
import json
import os
import sys
import time

TINY_S = 0.1
_EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
           "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
           "/jax/core/compile/backend_compile_duration": "compile"}
_current = {"test": None}
_rows: dict = collections.defaultdict(lambda: collections.defaultdict(float))


def _listener(event, duration, **_):
    kind = _EVENTS.get(event)
    if kind is None:
        return
    row = _rows[_current["test"] or "<outside a test>"]
    row[kind + "_s"] += duration
    row[kind + "_n"] += 1
    if kind == "compile" and duration < TINY_S:
        row["tiny_s"] += duration
        row["tiny_n"] += 1


def pytest_configure(config):
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_listener)


def pytest_runtest_protocol(item, nextitem):
    _current["test"] = item.nodeid
    _rows[item.nodeid]["start"] = time.time()


def pytest_runtest_logfinish(nodeid, location):
    row = _rows[nodeid]
    row["wall_s"] += time.time() - row.pop("start", time.time())
    _current["test"] = None


def pytest_unconfigure(config):
    import jax.monitoring

    jax.monitoring.unregister_event_duration_listener(_listener)
    out = os.environ.get("SUITE_COMPILE_OUT", "suite_compile")
    with open(f"{out}.{os.environ.get('PYTEST_XDIST_WORKER', 'main')}.jsonl", "w") as f:
        for test, row in _rows.items():
            f.write(json.dumps({"test": test, **row}) + "\n")


def summarize(prefix: str, top: int = 15) -> str:
    """Markdown tables from the rows under ``prefix``: per worker, per module, the slowest tests."""
    from steam_jax.report import markdown_table

    files = sorted(glob.glob(f"{prefix}.*.jsonl"))
    if not files:
        raise SystemExit(f"no {prefix}.*.jsonl files: run the suite with -p suite_compile first")
    rows = [dict(json.loads(line), worker=f[len(prefix) + 1:-len(".jsonl")]) for f in files for line in open(f)]
    cols = ("wall_s", "compile_s", "compile_n", "tiny_s", "tiny_n", "lower_s", "trace_s")

    def sums(group):
        return [round(sum(r.get(c, 0.0) for r in group), 1) if c.endswith("_s") else int(sum(r.get(c, 0) for r in group))
                for c in cols]

    def table(key, limit=None):
        groups = collections.defaultdict(list)
        for r in rows:
            groups[key(r)].append(r)
        body = sorted(([k, *sums(g)] for k, g in groups.items()), key=lambda b: -b[1])
        return markdown_table(["", "test wall s", "compile s", "compiles", "tiny s", "tiny", "lower s", "trace s"],
                              body[:limit])

    return "\n\n".join([table(lambda r: r["worker"]), table(lambda r: r["test"].split("::")[0], top),
                        table(lambda r: r["test"], top)])


if __name__ == "__main__":
    from _timing import provenance

    prefix = sys.argv[1] if len(sys.argv) > 1 else "suite_compile"
    print(provenance("suite_compile", f"the rows of {prefix}.*.jsonl (summarize on the machine that ran the suite)"))
    print(summarize(prefix))
