"""Every script in examples/ runs at its --tiny size and prints what it promises (the slow tier: each
script compiles its own programs in a fresh process)."""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import REPO  # the repository root

EXAMPLES = REPO / "examples"


def _run(name, tmp_path, *args):
    out = subprocess.run([sys.executable, str(EXAMPLES / name), "--tiny", *args], capture_output=True, text=True,
                         cwd=tmp_path, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def _rows(stdout):
    """Algorithm names of the markdown table rows."""
    return [line.split("|")[1].strip() for line in stdout.splitlines() if line.startswith("| ") and "---" not in line
            and not line.startswith("| algorithm")]


def test_every_example_is_tested():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == ["official_checkpoint.py", "own_policy.py", "quickstart.py",
                                                              "steam_sweep.py"]


@pytest.mark.slow
def test_quickstart(tmp_path):
    assert _rows(_run("quickstart.py", tmp_path)) == ["greedy", "greedy+steam", "mapf-gpt-2L2H64", "mapf-gpt-2L2H64+steam"]


@pytest.mark.slow
def test_steam_sweep(tmp_path):
    out = _run("steam_sweep.py", tmp_path)
    assert "4 settings x 2 episodes in one compiled function" in out
    assert len(_rows(out)) == 4 and "best: greedy-STEAM[alpha=" in out


@pytest.mark.slow
def test_own_policy(tmp_path):
    out = _run("own_policy.py", tmp_path)
    assert _rows(out) == ["polite-greedy", "polite-greedy+steam", "polite-greedy", "polite-greedy-STEAM"]  # API, CLI


@pytest.mark.slow
def test_official_checkpoint(tmp_path):
    pytest.importorskip("torch")
    out = _run("official_checkpoint.py", tmp_path, "--out-dir", str(tmp_path))
    assert "stand-in.pt -> " in out and (tmp_path / "converted.msgpack").is_file()
    assert _rows(out) == ["mapf-gpt-2L2H64", "mapf-gpt-2L2H64+steam"]
