"""Sweeps run the whole grid in one compiled function and equal separate runs; pictures are valid."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import jax
import numpy as np
import pytest

from steam_jax import evaluation, maps, sweep, viz
from steam_jax.env import EnvConfig
from steam_jax.policies.greedy import make_greedy_policy
from steam_jax.steam import SteamConfig, wrap

CFG = EnvConfig("soft", "nothing", 20, 5)


@pytest.fixture(scope="module")
def setup():
    m = maps.benchmark_maps("mazes")
    specs = evaluation.make_specs({k: m[k] for k in list(m)[:2]}, [12], [0])
    pol = wrap(make_greedy_policy(), SteamConfig(episode_steps=CFG.max_episode_steps))
    return specs, pol


def test_sweep_equals_separate_runs(setup):
    # STEAM's emergent term alone (alpha is its weight): the evaluation's sweep path, in the smallest
    # STEAM program; test_runner.py sweeps the temporal module's state
    specs, _ = setup
    pol = wrap(make_greedy_policy(), SteamConfig(episode_steps=CFG.max_episode_steps, spatial=False, temporal=False))
    params, labels, settings = sweep.make_param_grid(pol.params, {"alpha": [0.0, 2.0], "gamma_time": [4.0]})
    assert labels == ["[alpha=0,gamma_time=4]", "[alpha=2,gamma_time=4]"]
    res = evaluation.evaluate_policy(CFG, pol, params, specs, algorithm="s", sweep_labels=labels, progress=False)
    assert len(res) == 4
    per_label = []
    for label, s in zip(labels, settings):
        single_params = {"inner": pol.params["inner"], "steam": pol.params["steam"].replace(alpha=np.float32(s["alpha"]))}
        single = evaluation.evaluate_policy(CFG, pol, single_params, specs, algorithm="s", progress=False)
        got = [r for r in res if r["algorithm"] == "s" + label]
        assert len(got) == len(single) == len(specs)
        for a, b in zip(got, single):
            assert a["env_grid_search"] == b["env_grid_search"]
            for k in ("CSR", "ISR", "SoC", "makespan", "agent_density", "moves"):
                assert a["metrics"][k] == pytest.approx(b["metrics"][k]), (label, k)
        per_label.append([r["metrics"]["moves"] for r in got] + [r["metrics"]["SoC"] for r in got])
    # the grid is really applied: the two alphas give different episodes (a sweep that ignored the
    # grid and ran the default alpha=0.3 twice would fail here or in the comparison above). Here
    # alpha=0.3 happens to change no action of these short episodes, hence alpha=2.
    assert per_label[0] != per_label[1]
    rows = sweep.summarize_settings(res, labels, settings, "s")
    assert sweep.best_setting(rows)["label"] in labels


def test_labels_match_the_records_whatever_the_grid_order(setup):
    """The CLI builds ``{alpha, gamma_time, gamma_dist}`` in flag order; an ``Arm`` stores its sweep
    sorted, and its records carry the labels of that order. ``grid_settings`` (the CLI's and tune's
    table rows) gives the same labels, so no setting is left without its episodes."""
    from steam_jax.eval_plan import Arm

    _, pol = setup
    grid = {"alpha": [0.0, 0.3], "gamma_time": [4.0], "gamma_dist": [2.0, 4.0], "conflict_cost": [8.0]}
    arm = Arm("a", "greedy", steam=pol.config, sweep=grid)
    _, recorded, _ = sweep.make_param_grid(pol.params, dict(arm.sweep))
    labels, settings = sweep.grid_settings(grid)
    assert labels == recorded and labels[0] == "[alpha=0,conflict_cost=8,gamma_dist=2,gamma_time=4]"
    assert [s["gamma_dist"] for s in settings] == [2.0, 4.0, 2.0, 4.0]


def test_sweep_rejects_bad_grid(setup):
    _, pol = setup
    with pytest.raises(ValueError, match="unknown STEAM hyper-parameter"):
        sweep.make_param_grid(pol.params, {"alfa": [1.0]})
    with pytest.raises(ValueError, match=">= 0"):
        sweep.make_param_grid(pol.params, {"alpha": [-1.0]})


def test_render_svg_is_valid_and_animated(setup, tmp_path):
    specs, pol = setup
    task = evaluation.task_for_spec(specs[0], CFG)
    path = tmp_path / "ep.svg"
    m = viz.render_episode(CFG, pol, task, jax.random.PRNGKey(0), str(path), title="t")
    root = ET.parse(path).getroot()
    ns = "{http://www.w3.org/2000/svg}"
    circles = root.findall(f".//{ns}circle")
    # each agent: 3 trail dots + 1 body, all animated
    assert len(circles) == 4 * 12
    assert all(c.find(f"{ns}animate") is not None for c in circles)
    h, w = (int(x) for x in np.asarray(task.map_shape))
    episode = root.find(f".//{ns}g[@id='episode']")
    obstacle_rects = [r for r in episode.findall(f".//{ns}rect") if r.get("fill") == "#3a3a3a"]
    assert len(obstacle_rects) == int(np.asarray(task.obstacles)[:h, :w].sum())
    assert 0.0 <= m["ISR"] <= 1.0


def test_plot_vs_agents_writes_png(tmp_path):
    rows = [
        {"algorithm": a, "num_agents": n, "CSR": (0.5, 0.1), "makespan": (100.0, 5.0), "SoC": (900.0, 20.0)}
        for a in ("g", "g-STEAM") for n in (8, 16)
    ]
    p = tmp_path / "fig.png"
    viz.plot_vs_agents(rows, str(p))
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_render_svg_legend_and_first_frame_without_smil():
    # 1 agent on a 3x3 map, 2 steps: congestion and a penalty at step 0, another congestion cell at
    # step 1 only; the agent is re-routed at step 0 and delayed at step 1
    ns = "{http://www.w3.org/2000/svg}"
    svg = viz.render_svg(np.zeros((3, 3), bool), np.array([[[0, 0]], [[0, 1]]]), np.array([[2, 2]]),
                         congestion=[[(0, 1)], [(2, 0)]], penalised=[[(1, 1)], []],
                         rerouted=np.array([[True], [False]]), delayed=np.array([[False], [True]]))
    root = ET.fromstring(svg)
    labels = [t.text for t in root.find(f".//{ns}g[@id='legend']").iter(f"{ns}text")]
    assert labels == ["agent (faded dots: its trail)", "goal (outline in the agent's colour)", "obstacle",
                      "predicted congestion point", "cell penalised for a re-routed agent", "re-routed agent",
                      "delayed agent"]
    # a viewer without SMIL shows the static attributes: they must be frame 0's values
    crosses = [g for g in root.iter(f"{ns}g") if g.find(f"{ns}line") is not None and g.find(f"{ns}animate") is not None]
    assert sorted((g.find(f"{ns}line").get("x1"), g.get("opacity")) for g in crosses) == [("18", "1"), ("2", "0")]
    penalty = [r for r in root.iter(f"{ns}rect") if r.get("fill") == "#ff9900" and r.find(f"{ns}animate") is not None]
    assert [(r.get("x"), r.get("y"), r.get("opacity")) for r in penalty] == [("16", "16", "1")]
    body = [c for c in root.iter(f"{ns}circle") if c.get("stroke-width") == "2.5"]
    assert [c.get("stroke") for c in body] == ["#0055ff"]  # re-routed at step 0
    stroke_anim = [a for a in body[0].iter(f"{ns}animate") if a.get("attributeName") == "stroke"]
    assert stroke_anim[0].get("values") == "#0055ff;#ff8800"
    # circles are exactly the agents' bodies and trails; the legend draws none
    assert len(root.findall(f".//{ns}circle")) == 4


def test_render_svg_legend_without_steam_has_no_steam_marks():
    ns = "{http://www.w3.org/2000/svg}"
    root = ET.fromstring(viz.render_svg(np.zeros((2, 2), bool), np.array([[[0, 0]]]), np.array([[1, 1]])))
    labels = [t.text for t in root.find(f".//{ns}g[@id='legend']").iter(f"{ns}text")]
    assert labels == ["agent (faded dots: its trail)", "goal (outline in the agent's colour)", "obstacle"]
