"""Exact numpy port of PRIMAL2's ``Map_Generator.maze_generator`` (private; see ``maps.primal2_maze_map``).

Source: marmotlab/PRIMAL2, branch ``main``, ``Map_Generator.py`` (``maze_generator`` and its inner
``maze`` / ``generator``), restated here, not copied. The official code draws from numpy's *global*
legacy state (``np.random.randint / uniform / choice``); this port draws from a private
``np.random.RandomState(seed)`` with the same methods, arguments and order, so

    np.random.seed(seed); gen = maze_generator(env_size, wall_components, obstacle_density, go_straight)
    [gen()[0] for _ in range(k)]

equals ``Primal2MazeGenerator(seed, ...)`` called k times, cell for cell (``tests/test_primal2_maps.py``
checks fixtures produced by running the official file). Scalars ``x`` stand for the official ``(x, x)``
tuples: the official ``randint(x, x + 1)`` and ``uniform(x, x)`` are still called, so the stream is the
same either way.

What is shared with ``_toolbox_generators.maze_obstacles`` (pogema-toolbox's port of the same
generator) is the walker's candidate cells (``maze_steps``) and the idea: the toolbox uses
``numpy.random.Generator``, renormalises its direction weights and keeps the previous direction
after a failed first step, while PRIMAL2 draws the first step with ``randint`` until one succeeds and
then uses fixed probabilities with ``choice``. No draw can be reused, so the two walks stay separate
functions.

Do not "simplify" the draws: ``randint`` for the seed cell (column first), ``randint`` for an undirected
step, ``choice(n, p)`` for a directed one, with ``p`` computed by the same float expression.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

_SEED_MAX = 2**32 - 1  # np.random.RandomState accepts 0 .. 2**32 - 1


def _int_range(name: str, value, lo_min: int) -> tuple[int, int]:
    """An int or an inclusive (lo, hi) pair of ints, lo_min <= lo <= hi; anything else -> ValueError."""
    pair = value if isinstance(value, (tuple, list)) else (value, value)
    if len(pair) != 2:
        raise ValueError(f"{name} must be an int or a (min, max) pair, got {value!r}")
    out = []
    for v in pair:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"{name} must be an int or a (min, max) pair of ints, got {value!r}")
        out.append(int(v))
    if out[0] < lo_min or out[0] > out[1]:
        raise ValueError(f"{name} needs {lo_min} <= min <= max, got {value!r}")
    return out[0], out[1]


def _float_range(name: str, value) -> tuple[float, float]:
    """A float in [0, 1] or a (lo, hi) pair with 0 <= lo <= hi <= 1."""
    pair = value if isinstance(value, (tuple, list)) else (value, value)
    if len(pair) != 2:
        raise ValueError(f"{name} must be a number or a (low, high) pair, got {value!r}")
    try:
        lo, hi = (float(v) for v in pair)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or a (low, high) pair of numbers, got {value!r}") from None
    if not (0.0 <= lo <= hi <= 1.0):
        raise ValueError(f"{name} needs 0 <= low <= high <= 1, got {value!r}")
    return lo, hi


def check_seed(seed) -> int:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= _SEED_MAX:
        raise ValueError(f"seed must be an int in [0, 2**32 - 1] (numpy RandomState), got {seed!r}")
    return int(seed)


class Primal2MazeGenerator:
    """PRIMAL2's ``maze_generator(...)`` object: ``num_components`` is drawn once here, at construction.

    Args:
      seed: seeds the private ``RandomState`` (= ``np.random.seed(seed)`` before the official call).
      env_size: world size w, an int or an inclusive (min, max) range drawn per call; min >= 6 (the
        official ``assert min_size > 5``). The grid side is ``2 * (w // 2) + 3``.
      wall_components: segments per wall seed, an int or an inclusive (min, max) range drawn ONCE;
        min >= 0 (0 gives an empty interior, as in the official code).
      obstacle_density: PRIMAL2's density parameter d, a number or a (low, high) range, d ~ U(low, high)
        per call; 0 <= low <= high <= 1.
      go_straight: probability of continuing straight after a successful step, in [0, 1].
    Calling it returns the next map: (S, S) bool, True = obstacle, including the 1-cell obstacle border.
    """

    def __init__(self, seed, env_size=(10, 60), wall_components=(1, 21), obstacle_density=(0.0, 0.75),
                 go_straight: float = 0.8):
        self.seed = check_seed(seed)
        self.env_size = _int_range("env_size", env_size, 6)
        self.wall_components = _int_range("wall_components", wall_components, 0)
        self.obstacle_density = _float_range("obstacle_density", obstacle_density)
        try:
            g = float(go_straight)
        except (TypeError, ValueError):
            raise ValueError(f"go_straight must be a number in [0, 1], got {go_straight!r}") from None
        if not 0.0 <= g <= 1.0:
            raise ValueError(f"go_straight must be in [0, 1], got {go_straight!r}")
        self.go_straight = g
        self._rng = np.random.RandomState(self.seed)
        lo, hi = self.wall_components
        self.num_components = int(self._rng.randint(low=lo, high=hi + 1))

    def __call__(self) -> np.ndarray:
        rng = self._rng
        world_size = int(rng.randint(self.env_size[0], self.env_size[1] + 1))
        density = rng.uniform(self.obstacle_density[0], self.obstacle_density[1])  # drawn after the size
        return _maze(rng, world_size, world_size, density, self.num_components, self.go_straight)


def maze_steps(x: int, y: int, shape) -> list[tuple[int, int]]:
    """The (row, col) cells a maze walker at column ``x``, row ``y`` of a bordered ``shape`` grid may
    step to (two cells away, inside the border), in the order left, right, up, down: the order fixes
    which index a draw picks, here and in ``_toolbox_generators``."""
    out = []
    if x > 1:
        out.append((y, x - 2))
    if x < shape[1] - 2:
        out.append((y, x + 2))
    if y > 1:
        out.append((y - 2, x))
    if y < shape[0] - 2:
        out.append((y + 2, x))
    return out


def _maze(rng: np.random.RandomState, h: int, w: int, total_density: float, num_components: int,
          go_straight: float) -> np.ndarray:
    """The official inner ``maze(h, w, total_density)`` on ``rng``: (S_h, S_w) bool, True = obstacle."""
    shape = ((h // 2) * 2 + 3, (w // 2) * 2 + 3)
    n_seeds = int(shape[0] * shape[1] * total_density // num_components) if num_components != 0 else 0
    z = [[False] * shape[1] for _ in range(shape[0])]  # lists: scalar indexing is much faster than numpy
    z[0] = [True] * shape[1]
    z[-1] = [True] * shape[1]
    for row in z:
        row[0] = row[-1] = True
    for _ in range(n_seeds):
        x = int(rng.randint(0, shape[1] // 2)) * 2  # column first, as the official tuple assignment
        y = int(rng.randint(0, shape[0] // 2)) * 2
        z[y][x] = True
        last_dir = None  # the official 0: no successful step yet
        for _ in range(num_components):
            nbrs = maze_steps(x, y, shape)
            if not nbrs:  # cannot happen on S >= 3, kept so the loop mirrors the official guard
                continue
            if last_dir is None:
                ny, nx = nbrs[int(rng.randint(0, len(nbrs)))]
            else:
                diffs = [(ny - y, nx - x) for ny, nx in nbrs]
                i_f = diffs.index(last_dir) if last_dir in diffs else -1
                i_b = diffs.index((-last_dir[0], -last_dir[1]))
                if i_f < 0:
                    # Unreachable: after a successful step the walker sits on an interior even cell,
                    # which has all four neighbours. The official branch would divide by len - 1.
                    raise AssertionError("PRIMAL2 maze walker lost its forward neighbour")
                # Same float expression as the official code, so choice() sees identical weights.
                p = (1 - go_straight) * np.ones(len(nbrs)) / (len(nbrs) - 2)
                p[i_b] = 0
                p[i_f] = go_straight
                ny, nx = nbrs[int(rng.choice(len(nbrs), p=p))]
            if not z[ny][nx]:
                last_dir = (ny - y, nx - x)
                z[ny][nx] = True
                z[ny + (y - ny) // 2][nx + (x - nx) // 2] = True
                x, y = nx, ny
    return np.array(z, dtype=bool)


def largest_component_only(obstacles: np.ndarray) -> np.ndarray:
    """Obstacles with every free cell outside the largest 4-connected free component made an obstacle.

    Ties between equally large components go to the one whose first cell comes first in row-major
    order (scipy's label order). A map without free cells is returned unchanged.
    """
    obstacles = np.asarray(obstacles, dtype=bool)
    lab, n = ndimage.label(~obstacles)  # default structure = 4-connectivity
    if n <= 1:
        return obstacles.copy()
    sizes = np.bincount(lab.ravel())[1:]
    keep = 1 + int(np.argmax(sizes))
    return lab != keep
