"""``steam-jax tune``: the pick is the rule's argmax of the recorded tuning table, the written file gives
``eval --steam-config`` (and an eval config's ``steam: FILE``) the very setting validated on the held-out
split, the splits' maps are disjoint, and bad input stops before any compute, writing nothing."""

from __future__ import annotations

import dataclasses
import json

import pytest

from steam_jax import cli, eval_config, evaluation, tune
from steam_jax.steam import SteamConfig

# greedy with sampled actions and only the (cheap to compile) emergent module: alpha changes the sampled
# actions, so the candidates' episodes differ; 2 maps x 2 task seeds per split, 4 agents, 12 steps. The
# default setting is alpha 6, which crowds these agents apart (the worst candidate here), so the pick is
# another setting and the held-out split runs all three arms.
TUNE = ["tune", "--family", "maze", "--size", "8", "--tune-maps", "2", "--held-out-maps", "2", "--agents", "4",
        "--seeds", "0:2", "--max-steps", "12", "--action-mode", "sample", "--no-spatial", "--no-temporal",
        "--steam-alpha", "6", "--alpha", "0,0.3", "--gamma-time", "4", "--quiet"]


def _rule(rows):
    """tune.RULE written out: max mean ISR, then CSR, then the default, then the first row."""
    best = 0
    for i, r in enumerate(rows):
        b = rows[best]
        if (r["ISR"][0], r["CSR"][0], r["default"]) > (b["ISR"][0], b["CSR"][0], b["default"]):
            best = i
    return best


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune") / "tuned.json"
    assert cli.main([*TUNE, "--out", str(out)]) == 0
    return out, json.loads(out.read_text())


def test_the_pick_is_the_rules_argmax_of_the_recorded_table(tuned):
    _, doc = tuned
    rows = doc["tuning"]
    # the default (alpha 6) joined the grid: 0, 0.3 and 6, one module set
    assert [r["setting"] for r in rows] == [{"alpha": a, "gamma_time": 4.0} for a in (0.0, 0.3, 6.0)]
    assert [r["default"] for r in rows] == [False, False, True] and all(r["episodes"] == 4 for r in rows)
    assert doc["chosen"]["row"] == _rule(rows)
    assert not doc["chosen"]["is_default"], "alpha 6 no longer loses here: choose a default that does, so the " \
                                            "tuned arm differs from it"
    chosen = rows[doc["chosen"]["row"]]
    cfg = doc["steam_config"]
    assert (cfg["alpha"], cfg["emergent"], cfg["spatial"], cfg["temporal"]) == (chosen["setting"]["alpha"], True, False, False)
    assert doc["default"]["steam_config"]["alpha"] == 6 and doc["rule"] == tune.RULE
    # the candidates' episodes really differ (the table is not one setting three times)
    assert len({tuple(r["SoC"]) for r in rows}) > 1
    pol = doc["tuned_for"]["policy"]
    assert (pol["policy"], pol["action_mode"], pol["shield"], pol["stall_escape"]) == ("greedy", "sample", None, 0)


def test_the_splits_are_disjoint_and_recorded(tuned):
    _, doc = tuned
    sp = doc["splits"]
    assert sp["tuning"]["map_seeds"] == [10000, 10001] and sp["held_out"]["map_seeds"] == [20000, 20001]
    assert sp["tuning"]["episodes"] == sp["held_out"]["episodes"] == 4 and sp["tuning"]["candidates"] == 3
    tuning, held = (dict(map(tuple, doc["plans"][k]["maps"])) for k in ("tuning", "held_out"))
    assert len(tuning) == len(held) == 2
    assert not set(tuning) & set(held) and not set(tuning.values()) & set(held.values())  # names and map texts
    assert sorted(n[-5:] for n in tuning) == ["10000", "10001"] and sorted(n[-5:] for n in held) == ["20000", "20001"]
    val = doc["validation"]
    assert val["keys"] == ["ISR", "CSR", "SoC"]
    for name in ("tuned_vs_no_steam", "tuned_vs_default", "default_vs_no_steam"):
        assert val[name]["pairs"] == 4
        for k in val["keys"]:
            d = val[name][k]
            assert d["verdict"] == tune.verdict(k, d["mean"], d["ci95"])
    held = doc["plans"]["held_out"]["arms"]
    assert [a["alias"] for a in held] == ["greedy", "greedy-STEAM", "greedy-STEAM-tuned"]
    assert [a["steam"] and a["steam"]["config"]["alpha"] for a in held] == [None, 6, doc["steam_config"]["alpha"]]


def test_the_file_round_trips_into_eval_and_configs(tuned, tmp_path, monkeypatch, capsys):
    path, doc = tuned
    seen = []

    def evaluate(plan, **kw):  # the plan eval would run, not run
        seen.append(plan)
        return [{"algorithm": a.alias, "env_grid_search": {"map_name": "m", "num_agents": 4, "seed": 0},
                 "action_mode": "sample", "metrics": {k: 0.0 for k in evaluation.METRIC_KEYS}} for a in plan.arms]

    monkeypatch.setattr(evaluation, "evaluate", evaluate)
    assert cli.main(["eval", "--generator", "maze", "--size", "8", "--num-maps", "1", "--agents", "4", "--max-steps", "12",
                     "--action-mode", "sample", "--steam-config", str(path), "--quiet"]) == 0
    (arm,) = seen[0].plan.arms  # --steam-config alone runs the STEAM arm
    validated = doc["plans"]["held_out"]["arms"][-1]["steam"]  # the tuned arm
    assert seen[0].record["arms"][0]["steam"] == validated
    assert tune.config_fields(arm.steam) == doc["steam_config"]
    # render: the file implies --steam
    monkeypatch.undo()
    assert cli.main(["render", "--generator", "maze", "--size", "8", "--num-maps", "1", "--agents", "4", "--max-steps",
                     "12", "--steam-config", str(path), "--out", str(tmp_path / "e.svg")]) == 0
    assert "greedy-STEAM, argmax actions" in capsys.readouterr().out
    # an eval config (the paper scripts load theirs through parse_config) takes the file as its steam key
    cfg = eval_config.parse_config({"environment": {"max_episode_steps": 12},
                                    "algorithms": {"t": {"name": "greedy", "steam": path.name}}}, base_dir=path.parent)
    assert cfg.algorithms[0].steam == arm.steam
    # another episode length: the file's setting, set to the env as every STEAM arm is
    long = eval_config.parse_config({"environment": {"max_episode_steps": 40},
                                     "algorithms": {"t": {"name": "greedy", "steam": str(path)}}})
    assert long.algorithms[0].steam == dataclasses.replace(arm.steam, episode_steps=40)


def test_the_selection_rule_on_hand_made_rows():
    def row(isr, csr, default=False):
        return {"ISR": (isr, 0.1), "CSR": (csr, 0.1), "default": default}

    assert tune.choose([row(0.5, 0.0), row(0.7, 0.0), row(0.6, 1.0)]) == 1  # ISR first
    assert tune.choose([row(0.7, 0.0), row(0.7, 0.5), row(0.7, 0.25)]) == 1  # then CSR
    assert tune.choose([row(0.7, 0.5), row(0.7, 0.5, True), row(0.7, 0.5)]) == 1  # then the default
    assert tune.choose([row(0.7, 0.5), row(0.7, 0.5), row(0.2, 0.5, True)]) == 0  # then grid order
    assert tune.verdict("ISR", 0.1, 0.05) == "better" and tune.verdict("SoC", 0.1, 0.05) == "worse"
    assert tune.verdict("SoC", -3.0, 1.0) == "better" and tune.verdict("ISR", 0.1, 0.1) == "no significant difference"


def test_bad_input_fails_before_any_compute_and_writes_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(evaluation, "evaluate", lambda *a, **k: pytest.fail("computed before the refusal"))
    out = tmp_path / "t.json"
    base = [a for a in TUNE if a not in ("--quiet",)] + ["--quiet", "--out", str(out)]

    def with_(*extra, drop=()):
        args = list(base)
        for flag in drop:
            i = args.index(flag)
            del args[i:i + 2]
        return [*args, *extra]

    cases = [
        (with_("--family", "dungeon", drop=["--family"]), "unknown map family 'dungeon'"),
        (with_("--family", "warehouse", drop=["--family"]), "the warehouse is one fixed map"),
        (with_("--alpha", "", drop=["--alpha"]), "sweep values for alpha must be a non-empty list"),
        (with_("--grid", "alfa=1"), "unknown STEAM hyper-parameter 'alfa'"),
        (with_("--grid", "alpha=1"), "sweep alpha with --alpha"),
        (with_("--alpha", "0,0", drop=["--alpha"]), "lists a value of alpha twice"),
        (with_("--grid", "penalty=0"), "SteamConfig.penalty must be > 0"),
        (with_("--held-out-first-seed", "10001"), "the held-out split (map seeds 10001..10002) overlaps the tuning split "
                                                  "(map seeds 10000..10001)"),
        (with_("--tune-first-seed", "5"), "first seed must be an integer >= 128"),
        (with_("--held-out-maps", "0"), "the held-out split's map count must be an integer >= 1"),
        (with_("--held-out-maps", "1", "--seeds", "0", drop=["--seeds"]), "at least 2 held-out episodes"),
        (with_("--on-target", "restart"), "lifelong"),
        (with_("--modules", "spatial+speed"), "unknown STEAM module(s) ['speed']"),
        (with_("--modules", "emergent,emergent"), "module set emergent is listed twice"),
        (with_("--no-emergent"), "switches every module off"),
        (with_("--family", "random", "--density", "0", drop=["--family"]), "is the same map as tuning map"),
        (with_("--family", "primal2-maze", "--height", "9", drop=["--family"]), "primal2-maze family makes square maps"),
        (with_("--policy-option", "nope=1"), "takes no option(s) ['nope']"),
    ]
    for args, msg in cases:
        assert cli.main(args) == 2, msg
        assert msg in capsys.readouterr().err, msg
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_a_steam_config_file_is_checked(tuned, tmp_path, capsys):
    path, doc = tuned
    assert tune.load_steam_config(path) == tune.config_from_fields(doc["steam_config"], "x")
    bad = tmp_path / "bad.json"
    cases = [
        ("not json", "is not readable JSON"),
        (json.dumps({"format": "other"}), "is not a STEAM config file (format 'other'"),
        (json.dumps({**doc, "steam_config": {**doc["steam_config"], "speed": 1}}), "unknown: ['speed']"),
        (json.dumps({**doc, "steam_config": {k: v for k, v in doc["steam_config"].items() if k != "phi"}}),
         "missing: ['phi']"),
        (json.dumps({**doc, "steam_config": {**doc["steam_config"], "alpha": -1}}), "SteamConfig.alpha must be >= 0"),
    ]
    for text, msg in cases:
        bad.write_text(text)
        with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace("[", r"\[").replace("]", r"\]")):
            tune.load_steam_config(bad)
    with pytest.raises(ValueError, match="does not exist"):
        tune.load_steam_config(tmp_path / "none.json")
    small = ["eval", "--generator", "maze", "--size", "8", "--num-maps", "1", "--agents", "2", "--max-steps", "6", "--quiet"]
    # explicit STEAM flags conflict with the file rather than override it (or it them), even at default values
    assert cli.main([*small, "--steam-config", str(path), "--steam-alpha", "0.3", "--no-spatial"]) == 2
    assert "conflicts with --steam-alpha, --no-spatial" in capsys.readouterr().err
    assert cli.main([*small, "--steam-config", str(bad)]) == 2
    assert "SteamConfig.alpha must be >= 0" in capsys.readouterr().err
    cfg = tmp_path / "c.yaml"
    cfg.write_text("environment: {num_agents: 2}\nalgorithms: {g: {name: greedy}}\n")
    assert cli.main(["eval", "--config", str(cfg), "--steam-config", str(path)]) == 2
    assert "--steam-config applies to a single-policy eval; with --config" in capsys.readouterr().err
    assert cli.main(["eval", "--config", str(cfg), "--steam-alpha", "0.5"]) == 2
    assert "--steam-alpha applies to a single-policy eval" in capsys.readouterr().err


def test_steam_flag_help_states_steam_configs_defaults():
    """The STEAM flags default to None (so a flag given with --steam-config is seen); their help states
    SteamConfig's own default."""
    (sub,) = [a for a in cli.build_parser()._actions if hasattr(a, "choices") and isinstance(a.choices, dict)]
    ev = sub.choices["eval"]
    defaults = {f.name: f.default for f in dataclasses.fields(SteamConfig)}
    for a in ev._actions:
        dest = a.dest
        if dest in cli._STEAM_VALUES:
            assert a.default is None
            assert f"default: {defaults[cli._STEAM_VALUES[dest]]}" in a.help, (dest, a.help)


def test_the_default_is_the_check_and_the_paper_rule_is_one_flag(tmp_path):
    """SteamConfig() processes everything ('auto' buffers) and keeps the re-routes that pay; the paper's
    rule is SteamConfig.paper() = the defaults with reroute_check off, and --steam-paper-rule /
    `reroute_check: false` in a config are that rule."""
    from steam_jax import eval_config

    default, paper = SteamConfig(), SteamConfig.paper()
    assert default.reroute_check and default.conflict_cost == 16.0
    assert (default.max_points, default.pair_group, default.max_rerouted, default.max_delayed) == ("auto",) * 4
    assert not paper.reroute_check and dataclasses.replace(paper, reroute_check=True) == default
    assert SteamConfig.paper(max_points=64, reroute_check=True) == SteamConfig(max_points=64)
    ev = cli.build_parser().parse_args(["eval", "--steam-paper-rule", "--steam-alpha", "0.5"])
    assert cli._steam_config(ev) == SteamConfig.paper(alpha=0.5)
    assert cli._steam_config(cli.build_parser().parse_args(["eval"])) == default
    cfg = tmp_path / "c.yaml"
    cfg.write_text("environment: {num_agents: 2, max_episode_steps: 128}\nalgorithms:\n"
                   "  p: {name: greedy, steam: {reroute_check: false, conflict_cost: 4}}\n  d: {name: greedy, steam: true}\n")
    arms = {a.alias: a.steam for a in eval_config.load_config(cfg).algorithms}
    assert arms == {"p": SteamConfig.paper(conflict_cost=4.0), "d": default}
