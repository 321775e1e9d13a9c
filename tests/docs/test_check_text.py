""".ci/check_text.py: each production-narrative pattern is found on a small string, with its file:line,
and ordinary text about the software (including a table's provenance line) passes."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest
from conftest import REPO  # the repository root

SCRIPT = REPO / ".ci" / "check_text.py"


@pytest.fixture(scope="module")
def ct():
    spec = importlib.util.spec_from_file_location("check_text", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("line, what", [
    ("Session 12 reran the grid.", "session number"),
    ("measured in sessions 14-16", "session number"),
    ("the work period 3 rows", "session number"),
    ("| greedy | 4096 | 1x1 (s7) | 6.4 |", "session tag"),
    ("| s10 03:57 | 1 device |", "session tag"),
    ("Raw output: `results/env_step_s13.txt`.", "session tag"),
    ("passed in 832 s (stop 25)", "stop number"),
    ("right after CI run 41", "CI run number"),
    ("run #7 of the suite", "CI run number"),
    ("    nice -n 10 python experiments/x.py", "nice level"),
    ("quiet (nice-19 jobs beside)", "nice level"),
    ("measured beside a background job", "other jobs"),
    ("run beside the lifelong evaluation and a DDG job", "other jobs"),
    ("timed beside the scaling runs", "other jobs"),
    ("CLI flags (wired by the lead)", "who did what"),
    ("--data /work/data/train", "absolute machine path"),
    ("python x.py --out /tmp/p.json", "absolute machine path"),
    ("see /root/.cache/x", "absolute machine path"),
    ("as in ../shared/benchmark-maps", "outside the repository"),
    ("section 6 of specs/mapf_gpt.md", "spec file"),
])
def test_each_pattern_is_found_with_file_and_line(ct, line, what):
    found = ct.check_text("docs/x.md", f"first line\n{line}\n")
    assert found and all(f.startswith("docs/x.md:2: ") for f in found)
    assert any(what in f for f in found), found


@pytest.mark.parametrize("line", [
    "CPU: AMD EPYC 7B13, 2 cores; jax 0.10.2; 2026-12-17; `python experiments/bench/env_step.py`; 256 episodes",
    "A session of `steam-jax eval` resumes where it stopped.",
    "heapq.heappush(heap, np.int64(s0))",
    "assert abs(s16 - s32) < 0.03",
    "the loop may stop 0.5 s after the deadline",
    "tmp_path / 'run' holds the outputs; DATA_DIR/train is the data",
    "nicely done in 3 steps",
])
def test_text_about_the_software_passes(ct, line):
    assert ct.check_text("docs/x.md", line) == []


def test_path_rules_depend_on_where_the_file_is(ct):
    assert ct.check_text("tests/test_x.py", "SHARED = REPO.parent / '../shared'") == []
    assert ct.check_text("tests/test_x.py", "cmd --out /tmp/x") == []
    assert ct.check_text("steam_jax/x.py", "SHARED = '../shared'")
    assert ct.check_text("tests/test_x.py", "see specs/mapf_gpt.md")  # never cited, tests included


def test_allow_marker_and_cli_exit_status(ct, tmp_path):
    assert ct.check_text("docs/x.md", "session 3 <!-- check-text: allow -->") == []
    bad, good = tmp_path / "bad.md", tmp_path / "good.md"
    bad.write_text("ok\nran in session 9\n")
    good.write_text("ok\n")
    assert [f.split(": ")[0] for f in ct.check_files(tmp_path, ["bad.md", "good.md"])] == ["bad.md:2"]
    (tmp_path / "bin.msgpack").write_bytes(b"\0session 9")
    assert ct.check_files(tmp_path, ["bin.msgpack", "missing.md"]) == []  # binary and absent files skipped
    res = subprocess.run([sys.executable, str(SCRIPT), str(SCRIPT)], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout  # the checker itself is skipped, though it quotes every pattern
