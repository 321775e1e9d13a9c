"""Exact numpy reimplementation of pogema-toolbox 0.1.1's map generators (private).

Why not import pogema-toolbox: it pins wandb<=0.13.4, dask[distributed], pandas<=2.2.1, seaborn,
pydantic<=1.9.1 and importlib-metadata==4.13.0, none of which steam_jax needs; the generators
themselves are ~100 lines of numpy. They are restated here so the benchmark maps can be regenerated
from seeds without that dependency. Every random draw is made with the same ``numpy.random.Generator``
call, in the same order, with the same arguments as the toolbox, so the output is identical byte for
byte (checked against the toolbox itself and against the MAPF-GPT benchmark ``maps.yaml`` files in
``tests/test_maps.py``). Do not "clean up" the draw sequence: scalar ``rng.integers`` calls are not
interchangeable with a vectorised draw (numpy buffers 32-bit draws differently), and the float
arithmetic of the maze's direction probabilities must stay in this order.

Sources (Apache-2.0, https://github.com/Tviskaron/pogema-toolbox, version 0.1.1):
``pogema_toolbox/generators/random_generator.py`` (``MapRangeSettings``, ``generate_map``) and
``pogema_toolbox/generators/maze_generator.py`` (``MazeRangeSettings``, ``MazeGenerator``, itself
adapted from PRIMAL2's ``Map_Generator.py``).
"""

from __future__ import annotations

import numpy as np

from steam_jax._primal2_generators import maze_steps


#: ``MapRangeSettings()``'s inclusive ranges, in the order of its draws
MAP_RANGES = {"width": (17, 21), "height": (17, 21), "obstacle_density": (0.1, 0.3)}
#: ``MazeRangeSettings()``'s inclusive ranges, in the order of its draws
MAZE_RANGES = {"width": (5, 9), "height": (5, 9), "obstacle_density": (0.0, 1.0), "wall_components": (1, 8),
               "go_straight": (0.75, 0.85)}
_INTEGER = ("width", "height", "wall_components")  # the settings' int fields: rng.integers, the rest rng.uniform


def _range_sample(seed: int, defaults: dict, ranges: dict) -> dict:
    """The settings' ``sample(seed)``: one draw per range in the order of ``defaults`` (``ranges``,
    ``name=(min, max)``, override some), then the seed."""
    unknown = set(ranges) - set(defaults)
    if unknown:
        raise ValueError(f"unknown ranges {sorted(unknown)}; known: {list(defaults)}")
    rng = np.random.default_rng(seed)
    out = {}
    for name in defaults:
        lo, hi = ranges.get(name, defaults[name])
        out[name] = rng.integers(lo, hi + 1) if name in _INTEGER else rng.uniform(lo, hi)
    return {**out, "seed": seed}


def map_range_sample(seed: int, **ranges) -> dict:
    """``MapRangeSettings(...).sample(seed)``: width, height, obstacle_density of a random map (the
    keyword arguments of ``random_obstacles``); ``ranges`` override ``MAP_RANGES``."""
    return _range_sample(seed, MAP_RANGES, ranges)


def random_obstacles(seed: int, width: int, height: int, obstacle_density: float) -> np.ndarray:
    """``generate_map``: exactly ``int(width * height * density)`` obstacles by rejection sampling.

    Returns (height, width) bool, True = obstacle.
    """
    rng = np.random.default_rng(seed)
    grid = [[False] * int(width) for _ in range(int(height))]  # lists: scalar indexing is ~3x faster
    total_obstacles = int(width * height * obstacle_density)
    placed = 0
    while placed < total_obstacles:
        # Two scalar draws per try, x (column) first, exactly as the toolbox does.
        x = rng.integers(0, width)
        y = rng.integers(0, height)
        if not grid[y][x]:
            grid[y][x] = True
            placed += 1
    return np.array(grid, dtype=bool).reshape(int(height), int(width))


def maze_range_sample(seed: int, **ranges) -> dict:
    """``MazeRangeSettings(...).sample(seed)``: the keyword arguments of ``maze_obstacles``; ``ranges``
    override ``MAZE_RANGES``."""
    return _range_sample(seed, MAZE_RANGES, ranges)


def _select_random_neighbor(x, y, maze_shape, rng, last_direction, go_straight):
    """``MazeGenerator.select_random_neighbor``: a random cell two steps away (x = column)."""
    straight = (y + last_direction[0], x + last_direction[1])
    coords = maze_steps(x, y, maze_shape)
    probs = [go_straight if c == straight else (1 - go_straight) for c in coords]
    if not coords:
        return None, None, last_direction
    if all(p == go_straight for p in probs):
        probs = [1 / len(probs)] * len(probs)
    else:
        total = sum(probs)
        probs = [p / total for p in probs]
    chosen = rng.choice(range(len(coords)), p=probs)
    next_y, next_x = coords[chosen]
    return next_x, next_y, (next_y - y, next_x - x)


def maze_obstacles(
    width: int,
    height: int,
    obstacle_density: float,
    wall_components: int,
    go_straight: float,
    seed: int | None = None,
) -> np.ndarray:
    """``MazeGenerator.generate_maze``: PRIMAL2-style corridor maze.

    The output has odd sides: ``(2 * (height // 2) + 1, 2 * (width // 2) + 1)`` bool, True =
    obstacle. ``int(H' * W' * obstacle_density // wall_components)`` wall seeds are dropped on even
    cells of the bordered (H'+2, W'+2) grid; each grows up to ``wall_components`` two-cell segments,
    continuing straight with weight ``go_straight``.
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"maze width and height must be positive, got {width}x{height}")
    rng = np.random.default_rng(seed)
    maze_shape = ((height // 2) * 2 + 3, (width // 2) * 2 + 3)
    density = int(maze_shape[0] * maze_shape[1] * obstacle_density // wall_components) if wall_components != 0 else 0
    grid = np.zeros(maze_shape, dtype=bool)
    grid[0, :] = grid[-1, :] = True
    grid[:, 0] = grid[:, -1] = True
    for _ in range(density):
        x = rng.integers(0, maze_shape[1] // 2) * 2
        y = rng.integers(0, maze_shape[0] // 2) * 2
        grid[y, x] = True
        last_direction = (0, 0)
        for _ in range(wall_components):
            next_x, next_y, last_direction = _select_random_neighbor(x, y, maze_shape, rng, last_direction, go_straight)
            if next_x is not None and not grid[next_y, next_x]:
                grid[next_y, next_x] = True
                grid[next_y + (y - next_y) // 2, next_x + (x - next_x) // 2] = True
                x, y = next_x, next_y
    return grid[1:-1, 1:-1]


def benchmark_obstacles(kind: str, seed: int) -> np.ndarray:
    """A map of the MAPF-GPT benchmark's generators from ``seed``: ``'random'`` (``MapRangeSettings()``)
    or ``'maze'`` (``MazeRangeSettings`` with sides 17..21); (H, W) bool, True = obstacle."""
    if kind == "maze":
        return maze_obstacles(**maze_range_sample(seed, width=(17, 21), height=(17, 21)))
    if kind == "random":
        return random_obstacles(**map_range_sample(seed))
    raise ValueError(f"kind must be 'random' or 'maze', got {kind!r}")
