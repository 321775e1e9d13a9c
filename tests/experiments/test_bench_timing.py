"""experiments/bench/_timing.py, the benchmarks' one timing helper: what it calls, in which order, and
what it counts (no timing values are asserted)."""

from __future__ import annotations

import pytest
from conftest import load_experiment


@pytest.fixture(scope="module")
def timing():
    return load_experiment("bench/_timing.py", "_timing")


def test_first_call_apart_then_interleaved_rounds_with_prepare_outside(timing):
    calls = []
    fns = {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}
    t = timing.measure(fns, 3, warmup=1, prepare=lambda name: calls.append(f"prep {name}"))
    # first call and one warm-up per function, then three rounds of a, b; prepare before every call
    assert calls == (["prep a", "a", "prep a", "a", "prep b", "b", "prep b", "b"]
                     + ["prep a", "a", "prep b", "b"] * 3)
    assert set(t) == {"a", "b"} and all(len(x.walls) == len(x.cpus) == 3 for x in t.values())
    x = t["a"]
    assert x.wall_min <= x.wall and x.compile_s >= 0
    with pytest.raises(ValueError, match="repeats"):
        timing.measure(fns, 0)


def test_results_are_blocked_on_and_rounds_reported(timing):
    import jax.numpy as jnp

    seen = []
    t = timing.measure({"x": lambda: jnp.ones(3) * 2}, 2, on_round=lambda r, ts: seen.append((r, len(ts["x"].walls))))
    assert seen == [(0, 1), (1, 2)] and len(t["x"].walls) == 2


def test_ratio_and_provenance(timing):
    assert timing.ratio(3.0, 2.0) == "1.50x" and timing.ratio(1.0, None) == "n/a" and timing.ratio(1.0, 0) == "n/a"
    line = timing.provenance("bench", "4 tasks")
    assert line.startswith("# bench ") and "UTC" in line and "jax " in line and line.endswith("; 4 tasks")
    assert timing.describe().split(",")[0] == timing.cpu()["model"]


def test_parse_cells_runs_the_child_or_checks_the_cell_names(timing):
    import argparse

    def parser():
        ap = argparse.ArgumentParser()
        ap.add_argument("--cells", default="a,b")
        timing.add_child_flags(ap)
        return ap

    ran = []
    assert timing.parse_cells(parser(), ["--child", "--cell", "a", "--arm", "x"], {"a"}, ran.append) is None
    assert [(r.cell, r.arm) for r in ran] == [("a", "x")]
    assert timing.parse_cells(parser(), ["--cells", "b,a"], {"a", "b"}, ran.append).cells == ["b", "a"]
    with pytest.raises(SystemExit):  # argparse's error: "unknown cells ['c']"
        timing.parse_cells(parser(), ["--cells", "a,c"], {"a", "b"}, ran.append)
    assert len(ran) == 1
