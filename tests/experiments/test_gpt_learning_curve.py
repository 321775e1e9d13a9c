"""experiments/eval/gpt_learning_curve.py: argument checks, resume rules (one tiny rollout for resuming
mid-evaluation) and the paired column."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import Killed, counting_done, killed_after_first_chunk, load_experiment


@pytest.fixture(scope="module")
def curve():
    return load_experiment("eval/gpt_learning_curve.py", "gpt_learning_curve")


def test_checkpoint_argument_names_samples_and_refuses_missing_files(curve, tmp_path):
    f = tmp_path / "step_06000.msgpack"
    f.write_bytes(b"x")
    assert curve.parse_checkpoint(f"p3-06000={f}") == ("p3-06000", f, 6000 * 64)
    assert curve.parse_checkpoint(f"best={f}@12345") == ("best", f, 12345)
    assert curve.parse_checkpoint(f"best={f}")[2] is None
    with pytest.raises(ValueError, match="NAME=PATH"):
        curve.parse_checkpoint(str(f))
    with pytest.raises(FileNotFoundError, match="no file"):
        curve.parse_checkpoint(f"x={tmp_path / 'missing.msgpack'}")


def test_a_file_made_with_another_held_out_set_is_refused_before_any_rollout(curve, tmp_path):
    f = tmp_path / "a.msgpack"
    f.write_bytes(b"x")
    out = tmp_path / "curve.json"
    fields = curve.held_out_fields(curve.HELD_OUT)
    out.write_text(json.dumps({"format": curve.FORMAT, "held_out": {**fields, "eval_episodes": 32},
                               "dtype": "bfloat16", "rows": {}}))
    with pytest.raises(ValueError, match="another held-out config"):
        curve.main(["--checkpoint", f"a={f}", "--out", str(out)])
    with pytest.raises(ValueError, match="repeat"):
        curve.main(["--checkpoint", f"a={f}", "--checkpoint", f"a={f}", "--out", str(tmp_path / "o.json")])
    with pytest.raises(ValueError, match="--reference"):
        curve.main(["--checkpoint", f"a={f}", "--reference", "b", "--out", str(tmp_path / "o.json")])


def test_paired_column_is_the_mean_per_episode_difference(curve):
    def row(csr, isr):
        eps = [{"map": f"m{i}", "agents": a, "CSR": c, "ISR": s}
               for i, (a, c, s) in enumerate(zip((16, 16, 32, 32), csr, isr))]
        by = {a: {"CSR": [float(np.mean([e["CSR"] for e in eps if e["agents"] == int(a)])), 0.0],
                  "ISR": [float(np.mean([e["ISR"] for e in eps if e["agents"] == int(a)])), 0.0]}
              for a in ("16", "32")}
        return {"CSR": [float(np.mean(csr)), 0.0], "ISR": [float(np.mean(isr)), 0.0], "by_agents": by,
                "per_episode": eps, "samples": 64}
    doc = {"rows": {"ref": row([0, 1, 0, 0], [0.5, 1, 0.25, 0.5]),
                    "new": row([1, 1, 0, 1], [1, 1, 0.5, 1])}}
    # the episodes are listed in another order in one row: pairing is by (map, agents)
    doc["rows"]["new"]["per_episode"].reverse()
    (m, _), n = curve.paired(doc["rows"]["new"]["per_episode"], doc["rows"]["ref"]["per_episode"], "ISR")
    assert n == 4 and m == pytest.approx((0.5 + 0 + 0.25 + 0.5) / 4)
    table = curve.render(doc, ["ref", "new"], "ref")
    assert "| new | 64 | 0.750" in table and "+0.500 ±" in table and "+0.312 ±" in table


def test_a_row_written_meanwhile_by_another_process_is_kept(curve, tmp_path):
    out = tmp_path / "size.json"
    cfg = {"format": curve.FORMAT, "held_out": {"eval_episodes": 2}, "dtype": "bfloat16"}
    mine = {**cfg, "rows": {"old": {"CSR": [0.1, 0.0]}}}           # what this process read at its start
    out.write_text(json.dumps({**cfg, "rows": {"old": {"CSR": [0.1, 0.0]}, "theirs": {"CSR": [0.5, 0.0]}}}))
    merged = curve.add_row(out, mine, "mine", {"CSR": [0.9, 0.0]})  # the other arm finished first
    on_disk = json.loads(out.read_text())
    assert on_disk == merged and set(on_disk["rows"]) == {"old", "theirs", "mine"}
    assert on_disk["rows"]["mine"] == {"CSR": [0.9, 0.0]} and on_disk["rows"]["theirs"] == {"CSR": [0.5, 0.0]}


def test_a_file_replaced_meanwhile_by_another_config_is_refused_not_overwritten(curve, tmp_path):
    out = tmp_path / "size.json"
    cfg = {"format": curve.FORMAT, "held_out": {"eval_episodes": 2}, "dtype": "bfloat16"}
    theirs = json.dumps({**cfg, "dtype": "float32", "rows": {"theirs": {"CSR": [0.5, 0.0]}}})
    out.write_text(theirs)
    with pytest.raises(ValueError, match="another held-out config or dtype"):
        curve.add_row(out, {**cfg, "rows": {}}, "mine", {"CSR": [0.9, 0.0]})
    assert out.read_text() == theirs


def test_an_evaluation_killed_mid_way_resumes_from_its_last_chunk(curve, tmp_path, tiny_checkpoint, monkeypatch):
    """Each finished chunk waits in OUT.<sha>.partial, so a killed evaluation runs only the chunks it
    had not finished, and its row equals an uninterrupted run's."""
    from steam_jax.train.ddg import DDGConfig

    monkeypatch.setattr(curve, "HELD_OUT", DDGConfig(eval_episodes=2, eval_agents=(2, 3), eval_chunk=1,
                                                     max_episode_steps=6, window=2))
    real = curve.evaluate_held_out
    out, ref = tmp_path / "curve.json", tmp_path / "ref.json"
    argv = ["--checkpoint", f"tiny={tiny_checkpoint}", "--dtype", "float32", "--out"]
    monkeypatch.setattr(curve, "evaluate_held_out", killed_after_first_chunk(real))
    with pytest.raises(Killed):
        curve.main(argv + [str(out)])
    digest = curve.resumable.file_digest(tiny_checkpoint)
    part = curve.partial_run(out, {"held_out": curve.held_out_fields(curve.HELD_OUT), "dtype": "float32"}, digest).path
    assert part.name == f"curve.json.{digest[:16]}.partial"
    assert not out.exists() and [len(v) for v in json.loads(part.read_text())["arms"].values()] == [1]

    seen = []
    monkeypatch.setattr(curve, "evaluate_held_out", counting_done(real, seen))
    curve.main(argv + [str(out)])
    curve.main(argv + [str(ref)])
    assert seen == [1, 0] and not part.exists()
    a, b = (json.loads(p.read_text())["rows"]["tiny"] for p in (out, ref))
    assert a["episodes"] == 4 and a["per_episode"] == b["per_episode"] and a["CSR"] == b["CSR"]

    # a partial file of another dtype is refused, naming it
    third = tmp_path / "third.json"
    curve.partial_run(third, {"held_out": curve.held_out_fields(curve.HELD_OUT), "dtype": "bfloat16"}, digest).add(
        "tiny", {(0, 0): {"steps": 1, "CSR": 0.0, "ISR": 0.0}})
    with pytest.raises(ValueError, match="partial"):
        curve.main(argv + [str(third)])
