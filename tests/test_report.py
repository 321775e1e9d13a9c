"""steam_jax.report, the one table renderer: cells by hand, the summary table, and paired tables that
pair by episode, count pairs and leave out rows with nothing to pair."""

from __future__ import annotations

import pytest

from steam_jax import evaluation, report


def _rec(alg, map_name, n, **metrics):
    return {"algorithm": alg, "env_grid_search": {"map_name": map_name, "num_agents": n, "seed": 0}, "metrics": metrics}


def test_cells_by_hand():
    assert report.format_mean_ci((0.75, 0.125)) == "0.750 ± 0.125"
    assert report.format_diff((0.25, 0.0981)) == "+0.250 ± 0.098"
    assert report.format_diff((-0.5, 0.25), 1, "±") == "-0.5±0.2"
    assert report.format_value("CSR", (1.0, 0.0)) == "1.000±0.000"
    assert report.format_value("SoC", (1234.56, 7.89)) == "1234.6±7.9"
    assert report.format_value("runtime_per_step", (0.0015, 0.0002)) == "1.500±0.200"  # seconds shown in ms
    assert report.format_value("agent_density", (0.1234, 0.01)) == "0.123±0.010"
    assert report.markdown_table(["a", "b"], [[1, "x"], [2.5, None]]) == "| a | b |\n|---|---|\n| 1 | x |\n| 2.5 | None |"


def test_summary_table_is_the_cli_table():
    recs = [_rec("greedy", f"m{i}", 8, CSR=float(i % 2), ISR=0.5 + i / 10, SoC=100.0 + i) for i in range(4)]
    rows = evaluation.summarize(recs, keys=("CSR", "ISR", "SoC"))
    text = report.summary_table(rows, ("CSR", "ISR", "SoC"))
    m, c = evaluation.mean_ci([0.5, 0.6, 0.7, 0.8])
    assert text.splitlines()[0] == "| algorithm | num_agents | episodes | CSR | ISR | SoC |"
    assert text.splitlines()[2] == f"| greedy | 8 | 4 | 0.500±{evaluation.mean_ci([0, 1, 0, 1])[1]:.3f} | {m:.3f}±{c:.3f} | 101.5±1.3 |"
    assert evaluation.format_table(rows, keys=("CSR", "ISR", "SoC")) == text


def test_paired_table_pairs_by_episode_and_counts_pairs():
    arm = [_rec("b", "m0", 4, ISR=1.0), _rec("b", "m1", 4, ISR=0.5), _rec("c", "m1", 4, ISR=0.25)]
    ref = [_rec("a", "m1", 4, ISR=0.0), _rec("a", "m0", 4, ISR=0.5)]  # other order: pairing is by map, not position
    pick = lambda alg: [r for r in arm if r["algorithm"] == alg]  # noqa: E731
    rows = [([4], [(pick("b"), ref), (pick("c"), ref), ([], ref)]),  # b: m0 +0.5, m1 +0.5; c: m1 +0.25; nothing
            ([8], [([], ref), ([], ref), ([], ref)])]                 # no pairs at all: no row
    text = report.paired_table(["agents"], rows, ["b − a", "c − a", "d − a"], ("ISR",))
    lines = text.splitlines()
    assert lines[0] == "| agents | pairs | b − a ISR | c − a ISR | d − a ISR |" and len(lines) == 3
    assert lines[2] == "| 4 | 2/1/– | +0.500 ± 0.000 | +0.250 ± 0.000 | – |"
    custom = report.paired_table(["agents"], [([4], [(pick("b"), ref)])], ["this - old"], ("ISR",), header=lambda p, k: f"{k} {p}",
                                 count_head="episodes", fmt=lambda k, mc: report.format_diff(mc, 1, "±"))
    assert custom.splitlines()[0] == "| agents | episodes | ISR this - old |"
    assert custom.splitlines()[2] == "| 4 | 2 | +0.5±0.0 |"
    with pytest.raises(ValueError, match="2 sides for 1 pairs"):
        report.paired_table(["agents"], [([4], [(pick("b"), ref)] * 2)], ["this - old"], ("ISR",))
