"""experiments/bench/bfs.py --eager: both arms run, agree, and the table has one row per size."""

from __future__ import annotations

import pytest
from conftest import load_experiment


def test_eager_first_calls_table(capsys):
    bfs = load_experiment("bench/bfs.py", "bfs_bench")
    assert bfs.main(["--eager", "--sizes", "5,6", "--sources", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("# bfs --eager ") and lines[1].startswith("| size | unjitted")
    rows = [line.split(" | ") for line in lines[3:]]
    assert [r[0] for r in rows] == ["| 5x5", "| 6x6"] and all(r[3].endswith("x |") for r in rows)


def test_eager_refuses_the_options_it_does_not_use(capsys):
    bfs = load_experiment("bench/bfs.py", "bfs_bench")
    with pytest.raises(SystemExit):
        bfs.main(["--eager", "--sizes", "5", "--out", "rows.json"])  # would be silently unwritten
    assert "it takes no --out" in capsys.readouterr().err
