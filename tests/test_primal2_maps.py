"""PRIMAL2's maze generator (``maps.primal2_maze_map`` / ``Primal2MazeGenerator``) against the official code.

The expected maps below were produced by running the official ``Map_Generator.py`` of marmotlab/PRIMAL2
(branch ``main``, commit 49f75876502fce413d396d82f8da920cc8e84798) outside this repository, with a
stub ``Env_Builder`` module (``maze_generator`` does not use it), as::

    np.random.seed(seed)
    gen = maze_generator(env_size=ES, wall_components=WC, obstacle_density=OD, go_straight=GS)
    worlds = [gen()[0] for _ in range(k)]          # obstacles -1, free 0

Each world is written as rows of '#' (== -1) and '.' (== 0) joined by '\\n'; large ones are stored as
the first 16 hex digits of the sha256 of that string. The same check passed on 350 random settings
x 3 consecutive maps (sizes 6..79, wall components 0..28, densities 0..1, go_straight 0 / 0.5 / 0.8 / 1)
while the port was written.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from steam_jax import eval_config, maps, tasks

SMALL = (  # seed 0, env_size (10, 10), wall_components (3, 3), obstacle_density (0.5, 0.5), go_straight 0.8
    "#############\n#...#.#.#.#.#\n###.#.#.#.#.#\n#...........#\n#.#######.#.#\n#.....#...#.#\n#.#.#.#.#.#.#\n"
    "#.......#.#.#\n###.#.###.#.#\n#...#.#.#...#\n###.#.#.###.#\n#...........#\n#############"
)
SMALL2 = (  # seed 5, env_size (6, 6), wall_components (2, 2), obstacle_density (0.8, 0.8), go_straight 0.5
    "#########\n#.......#\n#####.#.#\n#.....#.#\n#.#.###.#\n#.#.....#\n#.###.#.#\n#.......#\n#########"
)
# (seed, env_size, wall_components, obstacle_density, go_straight) -> (side, sha256[:16])
HASHED = [
    ((1000, (40, 40), (1, 21), (0.3, 0.8), 0.8), (43, "de7ce9f706b7fbb2")),
    ((1001, (40, 40), (1, 21), (0.3, 0.8), 0.8), (43, "a9ee78e3304c5439")),
    ((1002, (40, 40), (1, 21), (0.3, 0.8), 0.8), (43, "48c1d69cdf1b10ea")),
    ((1003, (40, 40), (1, 21), (0.3, 0.8), 0.8), (43, "6e3211c4daf77c46")),
    ((11, (60, 60), (0, 0), (0.5, 0.5), 0.8), (63, "337ca784a3d18911")),  # no walls: border only
    ((12, (20, 20), (5, 5), (0.4, 0.4), 1.0), (23, "3e96a48975dc9ed3")),
    ((13, (20, 20), (5, 5), (0.4, 0.4), 0.0), (23, "7cc10f761fac66ed")),
    ((2**32 - 1, (41, 41), (20, 20), (1.0, 1.0), 0.8), (43, "99dafe6fb5de7b94")),
]
# One generator, three consecutive maps: seed 7, env_size (8, 30), wall_components (1, 21), density (0.2, 0.9)
STREAM = [(15, "69f24d2785e555ae"), (13, "6fc400f56bd34042"), (23, "0cdc7f2c48c4ae09")]


def _h(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _raw(seed, es, wc, od, gs=0.8):
    return maps.primal2_maze_map(seed, es, wc, od, gs, connected=False)


def test_small_maps_equal_official_cell_for_cell():
    assert _raw(0, (10, 10), (3, 3), (0.5, 0.5)) == SMALL
    assert _raw(5, (6, 6), (2, 2), (0.8, 0.8), 0.5) == SMALL2
    # scalars stand for the official (x, x) ranges: the same draws happen
    assert _raw(0, 10, 3, 0.5) == SMALL


@pytest.mark.parametrize("args,expected", HASHED)
def test_maps_equal_official(args, expected):
    text = _raw(*args)
    rows = text.split("\n")
    assert (len(rows), len(rows[0])) == (expected[0], expected[0])
    assert _h(text) == expected[1]


def test_generator_stream_equals_official_and_draws_components_once():
    gen = maps.Primal2MazeGenerator(7, env_size=(8, 30), wall_components=(1, 21), obstacle_density=(0.2, 0.9))
    nc = gen.num_components
    for side, digest in STREAM:
        g = gen()
        assert g.shape == (side, side)
        assert _h(maps.write_map(g)) == digest
    assert gen.num_components == nc


def test_structure_border_odd_cells_and_side():
    for seed in range(5):
        g = maps.parse_map(_raw(seed, (10, 40), (1, 21), (0.0, 1.0))).obstacles
        s = g.shape[0]
        assert g.shape == (s, s) and s % 2 == 1
        assert g[0].all() and g[-1].all() and g[:, 0].all() and g[:, -1].all()
        assert not g[1::2, 1::2].any()  # odd-odd cells are never walls: 1-wide corridors
    for w, side in ((6, 9), (7, 9), (40, 43), (41, 43)):
        assert len(_raw(1, w, 4, 0.5).split("\n")) == side


def test_realised_density_saturates_as_in_primal2():
    """PRIMAL2's maze generator (github.com/marmotlab/PRIMAL2) saturates. Over 20 maps, w = 40, interior
    fraction: d 0.3 -> 0.28-0.32, d 0.8 -> 0.35-0.42, i.e. the parameter's last 0.5 adds only a few
    percent. Checked per wall setting the PRIMAL2 plots use."""
    for walls in (1, 10, 20):
        frac = {}
        for d in (0.3, 0.5, 0.8):
            frac[d] = np.array([maps.parse_map(_raw(s, 40, walls, d)).obstacles[1:-1, 1:-1].mean() for s in range(20)])
        assert 0.25 <= frac[0.3].min() and frac[0.3].max() <= 0.345, (walls, frac[0.3])
        assert 0.33 <= frac[0.8].min() and frac[0.8].max() <= 0.44, (walls, frac[0.8])
        assert frac[0.3].mean() < frac[0.5].mean() <= frac[0.8].mean()
        assert frac[0.8].mean() - frac[0.5].mean() < 0.05  # saturation


def test_deterministic_and_seed_sensitive():
    a = maps.primal2_maze_map(3)
    assert maps.primal2_maze_map(3) == a
    assert maps.primal2_maze_map(4) != a
    g1, g2 = maps.Primal2MazeGenerator(9, 20, (1, 21), 0.5), maps.Primal2MazeGenerator(9, 20, (1, 21), 0.5)
    assert all(np.array_equal(g1(), g2()) for _ in range(3))


def test_mazes_are_connected_by_construction_so_connected_changes_nothing():
    """Walls only grow from a wall vertex (even cell) onto a FREE vertex two cells away, so on the
    lattice of even cells they form a forest attached to the border: no wall cycle can enclose a
    region, and the free cells are one 4-connected component although the official code never
    checks. ``connected=True`` is a guard and leaves every such map unchanged."""
    for seed in range(24):
        es, wc, od = (6 + 3 * seed, (0, 21), (0.0, 1.0)) if seed % 2 else (40, (1, 21), (0.3, 0.8))
        raw = _raw(seed, es, wc, od)
        assert tasks.components(maps.parse_map(raw).obstacles).max() == 1
        assert maps.primal2_maze_map(seed, es, wc, od) == raw
    assert not maps.parse_map(maps.primal2_maze_map(1, border=False)).obstacles.all()


def test_largest_component_tie_goes_to_first_in_row_major_order():
    g = maps.parse_map("..#..\n###..\n.....").obstacles  # sizes 2 (top-left) and 9
    assert np.array_equal(maps.largest_component(g), maps.parse_map("###..\n###..\n.....").obstacles)
    g = maps.parse_map("..#..\n#####\n.#...").obstacles  # 2, 2, 1, 3 -> the 3-cell one
    assert np.array_equal(maps.largest_component(g), maps.parse_map("#####\n#####\n##...").obstacles)
    g = maps.parse_map("..#..").obstacles  # tie 2 / 2 -> left
    assert np.array_equal(maps.largest_component(g), maps.parse_map("..###").obstacles)


def test_border_false_is_the_interior():
    full = maps.parse_map(maps.primal2_maze_map(5)).obstacles
    inner = maps.parse_map(maps.primal2_maze_map(5, border=False)).obstacles
    assert np.array_equal(full[1:-1, 1:-1], inner)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(seed=-1), "seed"),
        (dict(seed=2**32), "seed"),
        (dict(seed=1.5), "seed"),
        (dict(seed=True), "seed"),
        (dict(seed=0, env_size=5), "env_size"),
        (dict(seed=0, env_size=(40, 30)), "env_size"),
        (dict(seed=0, env_size=(10, 20, 30)), "env_size"),
        (dict(seed=0, env_size=40.0), "env_size"),
        (dict(seed=0, wall_components=-1), "wall_components"),
        (dict(seed=0, wall_components=(5, 2)), "wall_components"),
        (dict(seed=0, obstacle_density=1.2), "obstacle_density"),
        (dict(seed=0, obstacle_density=(0.8, 0.3)), "obstacle_density"),
        (dict(seed=0, obstacle_density="x"), "obstacle_density"),
        (dict(seed=0, go_straight=1.5), "go_straight"),
        (dict(seed=0, connected="yes"), "connected"),
    ],
)
def test_bad_arguments_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        maps.primal2_maze_map(**kwargs)


def test_eval_config_and_cli_generator():
    out = eval_config.resolve_maps({"generator": "primal2-maze", "size": 12, "density_range": [0.3, 0.8],
                                    "count": 2, "first_seed": 1000})
    assert list(out) == ["primal2-maze-12-seed-1000", "primal2-maze-12-seed-1001"]
    assert out["primal2-maze-12-seed-1000"] == maps.primal2_maze_map(1000, 12, (1, 21), (0.3, 0.8))
    with pytest.raises(ValueError, match="unknown primal2-maze key"):
        eval_config.resolve_maps({"generator": "primal2-maze", "height": 12})
    with pytest.raises(ValueError, match="not both"):
        eval_config.resolve_maps({"generator": "primal2-maze", "density": 0.3, "density_range": [0.3, 0.8]})

    from steam_jax import cli

    args = cli.build_parser().parse_args(["eval", "--generator", "primal2-maze", "--size", "10", "--density", "0.5",
                                          "--num-maps", "2"])
    found = cli._select_maps(args)
    assert list(found) == ["primal2-maze-10-d0.5-seed-000", "primal2-maze-10-d0.5-seed-001"]
    assert found["primal2-maze-10-d0.5-seed-001"] == maps.primal2_maze_map(1, 10, obstacle_density=0.5)
    args = cli.build_parser().parse_args(["eval", "--generator", "primal2-maze", "--height", "10"])
    with pytest.raises(ValueError, match="square"):
        cli._select_maps(args)
