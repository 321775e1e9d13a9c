"""experiments/eval/model_card_eval.py bookkeeping: the order of the plan, the shield-cell choice, importing
cells from a run with more episodes (e.g. the 32-episode target cells), and resuming a cell mid-way
(one tiny greedy cell is played for that)."""

from __future__ import annotations

import json

import pytest

from steam_jax import evaluation

from conftest import Killed, counting_done, killed_after_first_chunk, load_experiment


@pytest.fixture(scope="module")
def card():
    return load_experiment("eval/model_card_eval.py", "model_card_eval")


def test_plan_puts_the_model_arms_first_then_dense_then_all_shield_cells(card):
    sets = ["random", "mazes", "warehouse"]
    dense = card.plan(sets)
    full = card.plan(sets, shield_cells="all")
    n_cells = sum(len(v) for v in card.AGENTS.values())  # 18
    assert len(dense) == 3 * n_cells + 2 * 6 and len(full) == 5 * n_cells
    assert full[:len(dense)] == dense  # "all" only appends the sparse cells' shield arms
    assert {a[0] for _, _, a in dense[:3 * n_cells]} == {"greedy", "model", "model+STEAM"}
    assert {(s, n) for s, n, _ in dense[3 * n_cells:]} == {(s, n) for s, ns in card.SHIELD_CELLS.items() for n in ns}
    assert {(s, n) for s, n, a in full[len(dense):]}.isdisjoint({(s, n) for s, n, _ in dense[3 * n_cells:]})
    assert [a[0] for _, _, a in card.plan(["random"], {"random-16"})] == [a[0] for a in card.ARMS]
    with pytest.raises(ValueError, match="shield_cells"):
        card.plan(sets, shield_cells="some")


def _rec(set_name, n, arm, map_name):
    return {"env_grid_search": {"set": set_name, "num_agents": n, "map_name": map_name, "seed": 0},
            "algorithm": arm, "metrics": {"CSR": 1.0}}


def test_reuse_imports_only_missing_cells_of_a_matching_longer_run(card, tmp_path):
    setting = {"checkpoint": "c.msgpack", "sha256": "ab", "episodes": 16, "action_mode": "sample", "dtype": "bfloat16"}
    src = tmp_path / "targets.json"
    recs = [_rec("random", 16, "model", f"m{i}") for i in range(32)] + [_rec("random", 8, "model", "m0")]
    src.write_text(json.dumps({"setting": {**setting, "episodes": 32}, "records": recs}))
    got = card.reuse_records([src], setting, {("random", 8, "model")})
    assert len(got) == 32 and {r["env_grid_search"]["num_agents"] for r in got} == {16}
    for other, msg in ((dict(setting, episodes=8), "fewer than --episodes"),
                       (dict(setting, sha256="cd"), "was made with"),
                       ({k: v for k, v in setting.items() if k != "dtype"}, "was made with")):
        src.write_text(json.dumps({"setting": other, "records": recs}))
        with pytest.raises(SystemExit, match=msg):
            card.reuse_records([src], setting, set())


def test_earlier_checkpoint_column_takes_the_longest_run_per_cell_and_pairs_by_episode(card, tmp_path):
    def write(name, csrs):
        recs = [dict(_rec("random", 16, "model", f"m{i}"), metrics={"CSR": c, "ISR": c}) for i, c in enumerate(csrs)]
        p = tmp_path / name
        p.write_text(json.dumps({"setting": {"checkpoint": "v1.msgpack", "episodes": len(recs)}, "records": recs}))
        return p
    # the 32-episode file wins; in it only episode m0 succeeds (CSR 1/32)
    early = card.earlier_rows([write("grid.json", [0.0] * 4), write("targets.json", [1.0] + [0.0] * 31)])
    assert early[("random", 16)][0] == "v1" and early[("random", 16)][1]["episodes"] == 32
    recs = [dict(_rec("random", 16, arm, f"m{i}"), metrics={**{k: 0.5 for k in card.KEYS}, "CSR": c, "ISR": c})
            for arm in ("model", "model+STEAM") for i, c in enumerate((1.0, 0.5))]
    table = card.model_card_table(recs, "random", early)
    assert "earlier checkpoint CSR (episodes)" in table.splitlines()[0] and "episodes (model)" in table
    row = [line for line in table.splitlines() if line.startswith("| 16 |")][0]
    assert "| v1: 0.031±0.061 (32) |" in row and row.count("|") == 16
    # paired over the 2 episodes both played (m0: 1 - 1, m1: 0.5 - 0): +0.25, not the unpaired 0.75 - 1/32
    half = evaluation.mean_ci([0.0, 0.5])[1]
    assert f"| +0.250 ± {half:.3f}, +0.250 ± {half:.3f} (2) |" in row


def test_shield_pairs_are_per_episode_differences_by_hand(card):
    # two maze-32 episodes; CSR/ISR per arm and episode
    vals = {"model": (0.0, 1.0), "model+STEAM": (0.0, 0.0), "model+CS-PIBT": (1.0, 1.0), "model+CS-PIBT+STEAM": (1.0, 0.0)}
    recs = [dict(_rec("mazes", 32, arm, f"m{i}"), metrics={"CSR": v[i], "ISR": v[i] / 2}) for arm, v in vals.items()
            for i in range(2)]
    recs += [_rec("mazes", 48, "model", "m0")]  # a cell without shield arms gets no row
    table = card.shield_paired_table(recs, "mazes")
    rows = [line for line in table.splitlines() if line.startswith("| ")][1:]
    assert len(rows) == 1 and rows[0].startswith("| 32 | 2/2/2 |")
    one = evaluation.mean_ci([1.0, 0.0])[1]  # CS-PIBT − model: +1, 0
    assert rows[0].split(" | ")[2:4] == [f"+0.500 ± {one:.3f}", f"+0.250 ± {one / 2:.3f}"]
    assert rows[0].split(" | ")[4:6] == [f"-0.500 ± {one:.3f}", f"-0.250 ± {one / 2:.3f}"]  # +STEAM on the shield: 0, -1
    assert rows[0].split(" | ")[6] == f"+0.500 ± {one:.3f}"  # the shield under STEAM: +1, 0


def test_a_run_killed_mid_cell_resumes_from_its_last_episode(card, tmp_path, tiny_checkpoint, monkeypatch):
    """A cell's finished episodes go to OUT.partial after every chunk, so a run stopped mid-cell (killed,
    or out of time) runs only the rest of it, and the cell then equals an uninterrupted run's."""
    real = card.evaluation.evaluate_policy
    argv = ["--checkpoint", str(tiny_checkpoint), "--episodes", "3", "--cells", "random-8", "--arms", "greedy",
            "--chunk-size", "1", "--out"]
    out, ref = tmp_path / "card.json", tmp_path / "ref.json"
    monkeypatch.setattr(card.evaluation, "evaluate_policy", killed_after_first_chunk(real))
    with pytest.raises(Killed):
        card.main(argv + [str(out)])
    partial = card.resumable.partial_path(out)
    assert not out.exists() and partial.exists()
    assert [len(v) for v in json.loads(partial.read_text())["arms"].values()] == [1]

    seen = []
    monkeypatch.setattr(card.evaluation, "evaluate_policy", counting_done(real, seen))
    card.main(argv + [str(out)])
    card.main(argv + [str(ref)])
    assert seen == [1, 0] and not partial.exists()
    strip = lambda recs: [(r["env_grid_search"], {k: v for k, v in r["metrics"].items() if not k.startswith("runtime")})  # noqa: E731
                          for r in recs]
    assert strip(json.loads(out.read_text())["records"]) == strip(json.loads(ref.read_text())["records"])

    # episodes of another run's setting are refused, naming the file
    card.resumable.PartialRun(out, {"checkpoint": "other.msgpack"}).add("random-8 greedy", {(0, 0): {}})
    with pytest.raises(SystemExit, match="another evaluation"):
        card.main(argv + [str(out)])


def test_the_steam_arms_setting_comes_from_a_file_and_is_part_of_the_runs_setting(card, tmp_path, tiny_checkpoint):
    """--steam-config FILE sets the STEAM arms' SteamConfig; every field goes into the file's setting, so
    a file made with another STEAM setting is refused (and a bad file is an error naming it)."""
    import dataclasses

    from steam_jax import tune
    from steam_jax.steam import SteamConfig

    def config_file(name, cfg):
        path = tmp_path / name
        path.write_text(json.dumps({"format": tune.FORMAT, "steam_config": tune.config_fields(cfg)}))
        return path

    paper, checked = config_file("paper.json", SteamConfig.paper()), config_file("check.json", SteamConfig())
    out = tmp_path / "card.json"
    setting = {"checkpoint": tiny_checkpoint.name, "sha256": card.resumable.file_digest(tiny_checkpoint), "episodes": 1,
               "action_mode": "sample", "steam_config": tune.config_fields(SteamConfig.paper())}
    out.write_text(json.dumps({"setting": setting, "records": []}))
    argv = ["--checkpoint", str(tiny_checkpoint), "--episodes", "1", "--cells", "random-8", "--time-budget", "0",
            "--out", str(out), "--steam-config"]
    card.main(argv + [str(paper)])  # the same setting: resumes (nothing to run in a zero budget)
    with pytest.raises(SystemExit, match="was made with"):
        card.main(argv + [str(checked)])
    assert dataclasses.asdict(tune.load_steam_config(checked)) == tune.config_fields(SteamConfig())
    with pytest.raises(SystemExit, match="not a STEAM config file"):
        card.main(argv + [str(out)])


def test_steam_gain_rule_and_grid_mean_by_hand(card):
    """Per cell the paired ISR gain of each STEAM pair, the never-worse rule (CI upper bound > 0 or
    mean >= -0.01), and the grid mean of the per-cell means, beside another result file's."""
    isr = {("random", 8): {"model": (0.5, 0.5), "model+STEAM": (1.0, 0.5)},  # +0.25 ± ci
           ("mazes", 32): {"model": (1.0, 1.0), "model+STEAM": (0.9, 0.9),  # -0.1 exactly: worse
                           "model+CS-PIBT": (0.5, 0.5), "model+CS-PIBT+STEAM": (0.495, 0.495)}}  # -0.005: level
    recs = [dict(_rec(s, n, arm, f"m{i}"), metrics={"CSR": 0.0, "ISR": v[i]})
            for (s, n), arms in isr.items() for arm, v in arms.items() for i in range(2)]
    assert card.never_worse((-0.1, 0.2)) and card.never_worse((-0.005, 0.0)) and not card.never_worse((-0.1, 0.05))
    other = [dict(r, metrics={"CSR": 0.0, "ISR": 0.0}) for r in recs]  # another file's records: no gain anywhere
    lines = card.steam_gain_table(recs, other).splitlines()
    rows = {line.split(" | ")[0].lstrip("| "): line.split(" | ")[1:] for line in lines[2:]}
    assert set(rows) == {"random-8", "mazes-32", "grid mean"}
    half = evaluation.mean_ci([0.5, 0.0])[1]
    assert rows["random-8"][:3] == [f"+0.250 ± {half:.3f}", "yes", "+0.000"]
    assert rows["mazes-32"][:2] == ["-0.100 ± 0.000", "**NO**"] and rows["mazes-32"][3:5] == ["-0.005 ± 0.000", "yes"]
    assert rows["grid mean"][0] == "+0.075 (2 cells)" and rows["grid mean"][2] == "+0.000 (2 cells)"
    assert rows["grid mean"][3] == "-0.005 (1 cells)"
