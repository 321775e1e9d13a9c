"""experiments/bench/suite_compile.py: the plugin books each compile to the test that ran it."""

from __future__ import annotations

import json

from conftest import REPO, load_experiment

pytest_plugins = ["pytester"]


def test_compiles_are_booked_to_their_test_and_summarized(pytester, tmp_path, monkeypatch):
    sc = load_experiment("bench/suite_compile.py", "suite_compile")
    salt = abs(hash(str(tmp_path))) % 10_000  # a program no compilation cache holds
    pytester.makepyfile(test_two=f"""
        import jax, jax.numpy as jnp

        def test_jitted():
            jax.jit(lambda x: jnp.sin(x) * {salt}.0 + 1.0)(jnp.arange(7.0)).block_until_ready()

        def test_nothing():
            pass
    """)
    monkeypatch.setenv("SUITE_COMPILE_OUT", str(tmp_path / "s"))
    monkeypatch.delenv("PYTEST_XDIST_WORKER", raising=False)  # the inner run is no xdist worker: s.main.jsonl
    monkeypatch.syspath_prepend(str(REPO / "experiments" / "bench"))
    pytester.runpytest_inprocess("-p", "suite_compile", "-p", "no:cacheprovider").assert_outcomes(passed=2)
    rows = {r["test"].split("::")[1]: r for r in map(json.loads, open(tmp_path / "s.main.jsonl"))}
    assert rows["test_jitted"]["compile_n"] >= 1 and rows["test_jitted"]["trace_n"] >= 1
    assert rows["test_jitted"]["wall_s"] >= rows["test_jitted"]["compile_s"] > 0
    assert "compile_n" not in rows["test_nothing"]
    text = sc.summarize(str(tmp_path / "s"))
    assert "| main |" in text and "test_two.py::test_jitted" in text
