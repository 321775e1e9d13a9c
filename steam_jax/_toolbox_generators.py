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


def map_range_sample(
    seed: int,
    width_min: int = 17,
    width_max: int = 21,
    height_min: int = 17,
    height_max: int = 21,
    obstacle_density_min: float = 0.1,
    obstacle_density_max: float = 0.3,
) -> dict:
    """``MapRangeSettings(...).sample(seed)``: width, height, obstacle_density of a random map."""
    rng = np.random.default_rng(seed)
    return {
        "width": rng.integers(width_min, width_max + 1),
        "height": rng.integers(height_min, height_max + 1),
        "obstacle_density": rng.uniform(obstacle_density_min, obstacle_density_max),
        "seed": seed,
    }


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


def maze_range_sample(
    seed: int,
    width_min: int = 5,
    width_max: int = 9,
    height_min: int = 5,
    height_max: int = 9,
    obstacle_density_min: float = 0.0,
    obstacle_density_max: float = 1.0,
    wall_components_min: int = 1,
    wall_components_max: int = 8,
    go_straight_min: float = 0.75,
    go_straight_max: float = 0.85,
) -> dict:
    """``MazeRangeSettings(...).sample(seed)``: the keyword arguments of ``maze_obstacles``."""
    rng = np.random.default_rng(seed)
    width = rng.integers(width_min, width_max + 1)
    height = rng.integers(height_min, height_max + 1)
    obstacle_density = rng.uniform(obstacle_density_min, obstacle_density_max)
    wall_components = rng.integers(wall_components_min, wall_components_max + 1)
    go_straight = rng.uniform(go_straight_min, go_straight_max)
    return {
        "width": width,
        "height": height,
        "obstacle_density": obstacle_density,
        "wall_components": wall_components,
        "go_straight": go_straight,
        "seed": seed,
    }


def _select_random_neighbor(x, y, maze_shape, rng, last_direction, go_straight):
    """``MazeGenerator.select_random_neighbor``: a random cell two steps away (x = column)."""
    coords = []
    probs = []
    straight = (y + last_direction[0], x + last_direction[1])
    # Candidate order left, right, up, down, as in the toolbox (it fixes which index rng.choice picks).
    if x > 1:
        coords.append((y, x - 2))
    if x < maze_shape[1] - 2:
        coords.append((y, x + 2))
    if y > 1:
        coords.append((y - 2, x))
    if y < maze_shape[0] - 2:
        coords.append((y + 2, x))
    for c in coords:
        probs.append(go_straight if c == straight else (1 - go_straight))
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
