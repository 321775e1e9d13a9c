"""Tests for steam_jax.maps: parsing (POGEMA parity), loaders, generators, benchmark regeneration."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

from steam_jax import maps
from steam_jax.maps import MapSpec, parse_map, write_map
from conftest import SHARED  # the one place ../shared is resolved

BENCH_DIR = SHARED / "benchmark-maps"
# The toolbox reference runs in a subprocess of this interpreter (its generators seed numpy's global
# RNG); it needs the `[toolbox]` extra, which CI installs.
HAS_TOOLBOX = importlib.util.find_spec("pogema_toolbox") is not None
BENCH_FILES = {"random": "01-random", "mazes": "02-mazes", "warehouse": "03-warehouse"}


def _pogema_cfg(text):
    from pogema import GridConfig

    return GridConfig(map=text)


# --------------------------------------------------------------------------------------------- parse


def test_parse_plain_map_hand_values():
    spec = parse_map(".#.\n..#", name="m")
    np.testing.assert_array_equal(spec.obstacles, [[0, 1, 0], [0, 0, 1]])
    np.testing.assert_array_equal(spec.start_ok, ~spec.obstacles)
    np.testing.assert_array_equal(spec.goal_ok, ~spec.obstacles)
    assert spec.name == "m" and spec.shape == (2, 3) and spec.starts is None
    assert not spec.has_eligibility
    assert spec.density == pytest.approx(2 / 6)


def test_parse_eligibility_symbols_hand_values():
    spec = parse_map(".@\n$!\n#.")
    np.testing.assert_array_equal(spec.obstacles, [[0, 0], [0, 0], [1, 0]])
    np.testing.assert_array_equal(spec.start_ok, [[1, 1], [0, 0], [0, 1]])
    np.testing.assert_array_equal(spec.goal_ok, [[1, 0], [1, 0], [0, 1]])
    assert spec.has_eligibility


def test_spec_arrays_are_read_only():
    spec = parse_map("..")
    with pytest.raises(ValueError):
        spec.obstacles[0, 0] = True


@pytest.mark.parametrize(
    "text",
    [
        ".@\n$!\n#.",
        "..#..\n.#@#.\n$$!@@\n#####\n.....",
        "a.A\n.b.\nB.#",
        "  ..#\n  #..\n\n  ...  \n",  # indentation and blank lines, as POGEMA's str.split()
    ],
)
def test_parse_matches_pogema(text):
    spec = parse_map(text)
    cfg = _pogema_cfg(text)
    np.testing.assert_array_equal(spec.obstacles, np.array(cfg.map, bool))
    if cfg.possible_agents_xy is not None:
        ours_s = {tuple(p) for p in np.argwhere(spec.start_ok).tolist()}
        ours_g = {tuple(p) for p in np.argwhere(spec.goal_ok).tolist()}
        assert ours_s == set(map(tuple, cfg.possible_agents_xy))
        assert ours_g == set(map(tuple, cfg.possible_targets_xy))
    if cfg.agents_xy is not None:
        np.testing.assert_array_equal(spec.starts, cfg.agents_xy)
        np.testing.assert_array_equal(spec.goals, cfg.targets_xy)
    else:
        assert spec.starts is None


def test_parse_benchmark_maps_match_pogema():
    for name in ("validation-random-seed-007", "validation-mazes-seed-011"):
        which = "random" if "random" in name else "mazes"
        text = maps.benchmark_maps(which)[name]
        np.testing.assert_array_equal(parse_map(text).obstacles, np.array(_pogema_cfg(text).map, bool))
    text = maps.warehouse_map()
    cfg = _pogema_cfg(text)
    spec = parse_map(text)
    assert {tuple(p) for p in np.argwhere(spec.start_ok).tolist()} == set(map(tuple, cfg.possible_agents_xy))
    assert {tuple(p) for p in np.argwhere(spec.goal_ok).tolist()} == set(map(tuple, cfg.possible_targets_xy))


def test_letters_fixed_agents_ordered_by_letter():
    spec = parse_map("b.A\n.a.\nB.#")
    np.testing.assert_array_equal(spec.starts, [[1, 1], [0, 0]])  # a then b
    np.testing.assert_array_equal(spec.goals, [[0, 2], [2, 0]])
    assert spec.start_ok[0, 0] and spec.goal_ok[0, 0]


def test_list_of_rows_forms():
    ref = parse_map(".#.\n..#")
    assert parse_map([".#.", "..#"]) == ref
    assert parse_map([[0, 1, 0], [0, 0, 1]]) == ref
    assert parse_map(np.array([[0, 1, 0], [0, 0, 1]])) == ref
    assert parse_map(np.array([[False, True, False], [False, False, True]])) == ref
    assert parse_map([[0, 1, 0], [0, 0, 1]]) != parse_map(".#.\n.##")


@pytest.mark.parametrize(
    "text, match",
    [
        ("...\n..?", r"'\?' at row 1, col 2"),
        ("..\n.é", r"'é' at row 1, col 1"),
        ("...\n..", r"ragged.*row 1 has 2"),
        ("", "empty"),
        ("  \n\n ", "empty"),
        ([], "empty"),
        ([[0, 2], [0, 0]], r"value 2 at row 0, col 1"),
        ([[0, 0], [0]], "ragged"),
        ("a@A", "mix"),
        ("aA\n.a", "appears twice"),
        ("a..", r"no target for \['a'\]"),
        ("..B", r"no start for \['B'\]"),
        (42, "cannot parse"),
        ([1, 0], "map row 0 is 1"),
        ([[0, 1], "01"], "map row 1 is '01'"),
        (np.zeros(3), "2-D"),
    ],
)
def test_parse_errors(text, match):
    with pytest.raises(ValueError, match=match):
        parse_map(text)


def test_mapspec_validation():
    obs = np.array([[True, False]])
    with pytest.raises(ValueError, match="eligible"):
        MapSpec(obs, np.array([[True, True]]), ~obs)
    with pytest.raises(ValueError, match="shape"):
        MapSpec(obs, np.ones((2, 2), bool), ~obs)
    with pytest.raises(ValueError, match="together"):
        MapSpec(obs, ~obs, ~obs, starts=np.zeros((1, 2)))
    with pytest.raises(ValueError, match="starts has a cell outside the map or on an obstacle"):
        MapSpec(obs, ~obs, ~obs, starts=[[0, 0]], goals=[[0, 1]])
    with pytest.raises(ValueError, match="goals has a cell outside"):
        MapSpec(obs, ~obs, ~obs, starts=[[0, 1]], goals=[[1, 1]])


# --------------------------------------------------------------------------------------------- write


@pytest.mark.parametrize("text", [".#.\n..#", ".@\n$!\n#.", "b.A\n.a.\nB.#", "!!\n##"])
def test_write_round_trips_canonical_strings(text):
    assert write_map(parse_map(text)) == text


def test_write_round_trips_benchmark_maps():
    for which in maps.BENCHMARK_SETS:
        for name, text in list(maps.benchmark_maps(which).items())[:20]:
            assert write_map(parse_map(text)) == text, name


def test_parse_write_parse_random_specs():
    rng = np.random.default_rng(0)
    for _ in range(50):
        h, w = rng.integers(1, 8, size=2)
        obs = rng.random((h, w)) < 0.3
        s_ok = (rng.random((h, w)) < 0.7) & ~obs
        g_ok = (rng.random((h, w)) < 0.7) & ~obs
        spec = MapSpec(obs, s_ok, g_ok)
        assert parse_map(write_map(spec)) == spec
    assert write_map(np.array([[1, 0]], bool)) == "#."


def test_write_errors():
    obs = np.zeros((1, 30), bool)
    many = MapSpec(obs, ~obs, ~obs, starts=[[0, i] for i in range(27)], goals=[[0, 29 - i] for i in range(27)])
    with pytest.raises(ValueError, match="26"):
        write_map(many)


# --------------------------------------------------------------------------------------------- loaders


def test_load_maps_yaml(tmp_path):
    p = tmp_path / "maps.yaml"
    p.write_text('"m-1": |-\n  .#\n  ..\nm2: |-\n  @$\n  !.\nrows:\n  - ".."\n  - "#."\n')
    out = maps.load_maps_yaml(p)
    assert out == {"m-1": ".#\n..", "m2": "@$\n!.", "rows": "..\n#."}
    bad = tmp_path / "bad.yaml"
    bad.write_text("good: |-\n  ..\nbroken: |-\n  .?\n")
    with pytest.raises(ValueError, match=r"'broken'.*'\?' at row 0, col 1"):
        maps.load_maps_yaml(bad)
    assert maps.load_maps_yaml(bad, validate=False)["broken"] == ".?"
    notmap = tmp_path / "list.yaml"
    notmap.write_text("- a\n- b\n")
    with pytest.raises(ValueError, match="mapping"):
        maps.load_maps_yaml(notmap)
    num = tmp_path / "num.yaml"
    num.write_text("m: 3\n")
    with pytest.raises(ValueError, match="'m' is a int"):
        maps.load_maps_yaml(num)


def test_load_maps_yaml_reads_benchmark_file():
    path = BENCH_DIR / "03-warehouse.maps.yaml"
    if not path.exists():
        pytest.skip(f"benchmark maps not found at {BENCH_DIR}")
    assert maps.load_maps_yaml(path) == maps.benchmark_maps("warehouse")


def _write_movingai(path, rows, height=None, width=None):
    height = len(rows) if height is None else height
    width = len(rows[0]) if width is None else width
    path.write_text(f"type octile\nheight {height}\nwidth {width}\nmap\n" + "\n".join(rows) + "\n")
    return path


def test_load_movingai_map(tmp_path):
    p = _write_movingai(tmp_path / "a.map", ["@@@@@", "@.GS@", "@TWO@", "@...@", "@@@@@"])
    assert maps.load_movingai_map(p) == "#####\n#...#\n#####\n#...#\n#####"
    assert maps.load_movingai_map(p, remove_border=True) == "...\n###\n..."


@pytest.mark.parametrize(
    "rows, kw, match",
    [
        (["..", ".."], dict(height=3), "height 3"),
        (["..", "..."], dict(width=2), "row 1 has 3"),
        (["..", ".x"], {}, r"'x' at row 1, col 1"),
    ],
)
def test_load_movingai_errors(tmp_path, rows, kw, match):
    p = _write_movingai(tmp_path / "b.map", rows, **kw)
    with pytest.raises(ValueError, match=match):
        maps.load_movingai_map(p)


def test_load_movingai_header_errors(tmp_path):
    p = tmp_path / "c.map"
    p.write_text("type octile\nheight 2\nwidth 2\n..\n..\n")
    with pytest.raises(ValueError, match="header"):
        maps.load_movingai_map(p)
    p.write_text("type octile\nheight two\nwidth 2\nmap\n..\n..\n")
    with pytest.raises(ValueError, match="integer"):
        maps.load_movingai_map(p)


# --------------------------------------------------------------------------------------------- generators


def test_random_map_exact_count_and_determinism():
    for seed, (h, w, d) in enumerate([(17, 21, 0.1), (20, 20, 0.3), (8, 5, 0.5), (4, 4, 1.0), (6, 7, 0.0)]):
        text = maps.random_map(seed, h, w, d)
        assert text == maps.random_map(seed, h, w, d)
        spec = parse_map(text)
        assert spec.shape == (h, w)
        assert int(spec.obstacles.sum()) == int(h * w * d)
    assert maps.random_map(1, 20, 20, 0.3) != maps.random_map(2, 20, 20, 0.3)


def test_random_map_bernoulli_matches_pogema_generate_obstacles():
    from pogema import GridConfig
    from pogema.generator import generate_obstacles

    for seed in range(5):
        ref = generate_obstacles(GridConfig(width=9, height=6, density=0.3, seed=seed)).astype(bool)
        np.testing.assert_array_equal(parse_map(maps.random_map(seed, 6, 9, 0.3, method="bernoulli")).obstacles, ref)


def test_random_map_errors():
    with pytest.raises(ValueError, match="density"):
        maps.random_map(0, 5, 5, 1.5)
    with pytest.raises(ValueError, match="height"):
        maps.random_map(0, 0, 5, 0.2)
    with pytest.raises(ValueError, match="method"):
        maps.random_map(0, 5, 5, 0.2, method="perlin")


def test_maze_map_shape_determinism_and_structure():
    for h, w in [(17, 21), (19, 19), (40, 40), (8, 11)]:
        a = maps.maze_map(3, h, w, density=0.6)
        assert a == maps.maze_map(3, h, w, density=0.6)
        assert parse_map(a).shape == (h, w)
    assert maps.maze_map(3, 21, 21) != maps.maze_map(4, 21, 21)
    obs = parse_map(maps.maze_map(0, 21, 21, density=1.0)).obstacles
    # Walls grow only from even (bordered) cells: inner cells with both coordinates even are never walls.
    assert not obs[0::2, 0::2].any()
    assert not parse_map(maps.maze_map(0, 21, 21, density=0.0)).obstacles.any()


def test_maze_map_density_is_monotone_in_parameter_40x40():
    params = [0.3, 0.5, 0.8]
    means = [np.mean([parse_map(maps.maze_map(s, 40, 40, density=d)).density for s in range(6)]) for d in params]
    assert means[0] < means[1] < means[2]
    assert 0.25 < means[0] < 0.36 and 0.38 < means[2] < 0.47  # PRIMAL2 generator saturates near 0.43


def test_maze_map_equals_benchmark_mazes_from_their_settings():
    # Benchmark mazes: toolbox sides are rounded up to odd, so maze_map(odd sides) equals them and
    # maze_map(sampled sides) equals them cropped.
    from steam_jax import _toolbox_generators as tb

    bench = maps.benchmark_maps("mazes")
    for seed in range(16):
        st = tb.maze_range_sample(seed, width=(17, 21), height=(17, 21))
        ref = bench[f"validation-mazes-seed-{seed:03d}"]
        args = (st["obstacle_density"], st["wall_components"], st["go_straight"])
        h_odd, w_odd = 2 * (st["height"] // 2) + 1, 2 * (st["width"] // 2) + 1
        assert maps.maze_map(seed, h_odd, w_odd, *args) == ref
        cropped = "\n".join(r[: st["width"]] for r in ref.split("\n")[: st["height"]])
        assert maps.maze_map(seed, st["height"], st["width"], *args) == cropped


def test_range_samples_draw_in_the_settings_order():
    from steam_jax import _toolbox_generators as tb

    rng = np.random.default_rng(7)  # MazeRangeSettings.sample: width, height, density, walls, straight
    want = {"width": rng.integers(17, 22), "height": rng.integers(17, 22), "obstacle_density": rng.uniform(0.0, 1.0),
            "wall_components": rng.integers(1, 9), "go_straight": rng.uniform(0.75, 0.85), "seed": 7}
    assert tb.maze_range_sample(7, height=(17, 21), width=(17, 21)) == want  # keyword order changes no draw
    assert list(tb.map_range_sample(3)) == ["width", "height", "obstacle_density", "seed"]
    with pytest.raises(ValueError, match="unknown ranges"):
        tb.map_range_sample(0, walls=(1, 2))
    with pytest.raises(ValueError, match="kind"):
        tb.benchmark_obstacles("warehouse", 0)


def test_maze_map_errors():
    with pytest.raises(ValueError, match="density"):
        maps.maze_map(0, 9, 9, density=-0.1)
    with pytest.raises(ValueError, match="wall_components"):
        maps.maze_map(0, 9, 9, wall_components=0)
    with pytest.raises(ValueError, match="go_straight"):
        maps.maze_map(0, 9, 9, go_straight=2.0)


def test_warehouse_default_is_benchmark_layout():
    text = maps.warehouse_map()
    rows = text.split("\n")
    assert (len(rows), len(rows[0])) == (33, 46)
    assert {c: text.count(c) for c in "@$#!."} == {"@": 192, "$": 480, "#": 240, "!": 606, ".": 0}
    assert rows[0] == "!" * 46
    assert rows[2] == "!@@!@@!" + "!".join(["#" * 10] * 3) + "!@@!@@!"
    assert rows[3] == "!@@!@@!" + "!".join(["$" * 10] * 3) + "!@@!@@!"


def test_warehouse_parameters_scale_layout():
    text = maps.warehouse_map(shelf_rows=2, shelves_per_row=2, shelf_width=3, shelf_height=2, shelf_gap=2,
                              aisle_height=2, start_columns=1, start_width=1)
    rows = text.split("\n")
    # height = 2*(2+1) + 2*(2+2) = 14; width = 2*(1+1*2) + 2*3 + 1*2 = 14
    assert (len(rows), len(rows[0])) == (14, 14)
    assert rows[0] == rows[1] == "!" * 14
    assert rows[2] == "!@!$$$!!$$$!@!"
    assert rows[3] == rows[4] == "!@!###!!###!@!"
    assert rows[5] == rows[2]
    assert rows[6] == rows[7] == "!" * 14
    with pytest.raises(ValueError, match="shelf_width"):
        maps.warehouse_map(shelf_width=0)
    with pytest.raises(ValueError, match="aisle_height"):
        maps.warehouse_map(aisle_height=0)


# --------------------------------------------------------------------------------------------- benchmark


@pytest.mark.parametrize("which", maps.BENCHMARK_SETS)
def test_benchmark_maps_equal_mapf_gpt_files_byte_for_byte(which):
    path = BENCH_DIR / f"{BENCH_FILES[which]}.maps.yaml"
    if not path.exists():
        pytest.skip(f"benchmark maps not found at {path}")
    with open(path) as f:
        ref = yaml.safe_load(f)
    got = maps.benchmark_maps(which)
    assert list(got) == list(ref)
    for name in ref:
        assert got[name] == ref[name], name
    assert len(got) == (1 if which == "warehouse" else 128)


def test_benchmark_maps_cached_but_fresh_dict():
    a = maps.benchmark_maps("random")
    a.pop("validation-random-seed-000")
    assert "validation-random-seed-000" in maps.benchmark_maps("01-random")
    with pytest.raises(ValueError, match="unknown benchmark set"):
        maps.benchmark_maps("movingai")


_TOOLBOX_SCRIPT = """
import json
from pogema_toolbox.generators.random_generator import MapRangeSettings, generate_map
from pogema_toolbox.generators.maze_generator import MazeRangeSettings, MazeGenerator
out = {"random": [generate_map(MapRangeSettings().sample(s)) for s in (128, 300, 639)],
       "maze": [MazeGenerator.generate_maze(**MazeRangeSettings().sample(s)) for s in (128, 999, 2175)],
       "maze40": [MazeGenerator.generate_maze(40, 40, d, 4, 0.8, seed=s) for s, d in ((1, 0.3), (2, 0.8))]}
print(json.dumps(out))
"""


def test_generators_equal_installed_pogema_toolbox_on_other_seeds():
    """Training-set seeds, the toolbox's default 5..9 maze range and 40x40 dense mazes."""
    if not HAS_TOOLBOX:
        pytest.skip("pogema-toolbox is not installed (pip install -e '.[toolbox]')")
    from steam_jax import _toolbox_generators as tb

    ref = json.loads(subprocess.run([sys.executable, "-c", _TOOLBOX_SCRIPT], capture_output=True, text=True,
                                    check=True, timeout=120).stdout)
    ours_random = []
    for s in (128, 300, 639):
        st = tb.map_range_sample(s)
        ours_random.append(maps.random_map(s, st["height"], st["width"], st["obstacle_density"]))
    assert ours_random == ref["random"]
    ours_maze = [maps._grid_to_str(tb.maze_obstacles(**tb.maze_range_sample(s))) for s in (128, 999, 2175)]
    assert ours_maze == ref["maze"]
    ours40 = [maps._grid_to_str(tb.maze_obstacles(40, 40, d, 4, 0.8, seed=s)) for s, d in ((1, 0.3), (2, 0.8))]
    assert ours40 == ref["maze40"]
    # maze_map crops the toolbox's 41x41 output to the requested 40x40.
    assert maps.maze_map(1, 40, 40, 0.3, 4, 0.8) == "\n".join(r[:40] for r in ref["maze40"][0].split("\n")[:40])


@pytest.mark.parametrize("which", maps.BENCHMARK_SETS)
def test_benchmark_eval_config_matches_eval_yaml(which):
    cfg = maps.benchmark_eval_config(which)
    assert set(cfg["maps"]) == set(maps.benchmark_maps(which))
    path = BENCH_DIR / f"{BENCH_FILES[which]}.eval.yaml"
    if not path.exists():
        pytest.skip(f"eval config not found at {path}")
    with open(path) as f:
        env = yaml.safe_load(f)["environment"]
    grid = lambda v: tuple(v["grid_search"]) if isinstance(v, dict) else (v,)
    assert cfg["maps"] == grid(env["map_name"])
    assert cfg["num_agents"] == grid(env["num_agents"])
    assert cfg["seeds"] == grid(env["seed"])
    assert cfg["max_episode_steps"] == env["max_episode_steps"]
    assert (cfg["on_target"], cfg["collision_system"], cfg["observation_type"]) == (
        env["on_target"], env["collision_system"], env["observation_type"])
    assert cfg["name"] == BENCH_FILES[which]


def test_benchmark_eval_config_hand_values():
    assert maps.benchmark_eval_config("03-warehouse")["seeds"] == tuple(range(128))
    assert maps.benchmark_eval_config("warehouse")["num_agents"] == (32, 64, 96, 128, 160, 192)
    assert maps.benchmark_eval_config("mazes")["num_agents"] == (8, 16, 24, 32, 48, 64)
    assert maps.benchmark_eval_config("random")["obs_radius"] == 5
    with pytest.raises(ValueError, match="unknown benchmark set"):
        maps.benchmark_eval_config("05-puzzles")


# --------------------------------------------------------------------------------------------- padding


def test_pad_obstacles_and_stack_grids():
    g = np.array([[0, 1], [0, 0]], bool)
    p = maps.pad_obstacles(g, (3, 4))
    np.testing.assert_array_equal(p, [[0, 1, 1, 1], [0, 0, 1, 1], [1, 1, 1, 1]])
    np.testing.assert_array_equal(maps.pad_obstacles(g, (2, 2)), g)
    with pytest.raises(ValueError, match="smaller"):
        maps.pad_obstacles(g, (1, 4))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        maps.pad_obstacles(np.zeros(3, bool), (3, 3))
    s = maps.stack_grids([g, np.zeros((1, 3), bool), parse_map("#\n.\n.")])
    assert s.shape == (3, 3, 3) and s.dtype == bool
    np.testing.assert_array_equal(s[1], [[0, 0, 0], [1, 1, 1], [1, 1, 1]])
    np.testing.assert_array_equal(s[2], [[1, 1, 1], [0, 1, 1], [0, 1, 1]])
    with pytest.raises(ValueError, match="at least one"):
        maps.stack_grids([])
