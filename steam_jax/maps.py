"""Maps: POGEMA map strings, loaders, generators and the MAPF-GPT benchmark maps (host side, numpy).

Map strings follow POGEMA 1.4.0 (``GridConfig.str_map_to_list``):

* ``.`` free, ``#`` obstacle;
* ``@`` free, start-eligible only; ``$`` free, goal-eligible only; ``!`` free, neither. When any of
  ``@ $ !`` appears, ``.`` is eligible for both; without them every free cell is eligible for both;
* ``a``-``z``: agent start, ``A``-``Z``: that agent's target (paired by letter, agents ordered by
  letter). Recorded as fixed ``MapSpec.starts`` / ``MapSpec.goals``; letter cells are free and
  eligible for both. As in POGEMA, letters cannot be mixed with ``@ $ !``.

Rows are separated by whitespace (POGEMA splits the string with ``str.split()``), so indentation and
blank lines are ignored. Everything here returns numpy arrays or strings; nothing is jitted.

Generators (all deterministic in an integer ``seed``, using ``numpy.random.default_rng`` because the
benchmark maps were produced that way): ``random_map``, ``maze_map``, ``warehouse_map``.
``primal2_maze_map`` is PRIMAL2's own maze generator, seeded through ``numpy.random.RandomState`` as the
official code's global numpy state is.
``benchmark_maps`` regenerates the MAPF-GPT validation sets exactly (see ``_toolbox_generators``).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from steam_jax import _toolbox_generators as _tb
from steam_jax import _primal2_generators as _p2
from steam_jax._primal2_generators import Primal2MazeGenerator

__all__ = [
    "MapSpec",
    "parse_map",
    "write_map",
    "load_maps_yaml",
    "load_movingai_map",
    "random_map",
    "maze_map",
    "warehouse_map",
    "primal2_maze_map",
    "Primal2MazeGenerator",
    "largest_component",
    "benchmark_maps",
    "benchmark_eval_config",
    "pad_obstacles",
    "stack_grids",
    "BENCHMARK_SETS",
]

_SPECIALS = frozenset("@$!")


@dataclasses.dataclass(frozen=True, eq=False)
class MapSpec:
    """A parsed map. Arrays are read-only numpy arrays.

    Attributes:
      obstacles: (H, W) bool, True = obstacle.
      start_ok: (H, W) bool, cells a sampled start may use (always False on obstacles).
      goal_ok: (H, W) bool, cells a sampled goal may use (always False on obstacles).
      name: optional map name.
      starts: (N, 2) int32 (row, col) fixed starts from letters ``a``-``z``, or None.
      goals: (N, 2) int32 fixed goals from letters ``A``-``Z`` (same order), or None.
    """

    obstacles: np.ndarray
    start_ok: np.ndarray
    goal_ok: np.ndarray
    name: str | None = None
    starts: np.ndarray | None = None
    goals: np.ndarray | None = None

    def __post_init__(self):
        obstacles = np.asarray(self.obstacles, dtype=bool)
        if obstacles.ndim != 2 or obstacles.size == 0:
            raise ValueError(f"MapSpec.obstacles must be a non-empty (H, W) array, got shape {obstacles.shape}")
        fields = {"obstacles": obstacles}
        for f in ("start_ok", "goal_ok"):
            a = np.asarray(getattr(self, f), dtype=bool)
            if a.shape != obstacles.shape:
                raise ValueError(f"MapSpec.{f} has shape {a.shape}, obstacles have {obstacles.shape}")
            if np.any(a & obstacles):
                raise ValueError(f"MapSpec.{f} marks obstacle cells as eligible")
            fields[f] = a
        if (self.starts is None) != (self.goals is None):
            raise ValueError("MapSpec.starts and MapSpec.goals must be given together")
        if self.starts is not None:
            for f in ("starts", "goals"):
                fields[f] = np.asarray(getattr(self, f), dtype=np.int32).reshape(-1, 2)
            if fields["starts"].shape != fields["goals"].shape:
                raise ValueError("MapSpec.starts and MapSpec.goals have different numbers of agents")
            h, w = obstacles.shape
            for f in ("starts", "goals"):
                p = fields[f]
                inside = (p[:, 0] >= 0) & (p[:, 0] < h) & (p[:, 1] >= 0) & (p[:, 1] < w)
                if not inside.all() or obstacles[p[inside, 0], p[inside, 1]].any():
                    raise ValueError(f"MapSpec.{f} has a cell outside the map or on an obstacle")
        for k, v in fields.items():
            v = v.copy()
            v.flags.writeable = False
            object.__setattr__(self, k, v)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.obstacles.shape)

    @property
    def has_eligibility(self) -> bool:
        """True when some free cell is not eligible for both starts and goals (``@ $ !`` used)."""
        free = ~self.obstacles
        return bool(np.any(self.start_ok != free) or np.any(self.goal_ok != free))

    @property
    def density(self) -> float:
        return float(self.obstacles.mean())

    def __eq__(self, other):
        if not isinstance(other, MapSpec):
            return NotImplemented
        same = lambda a, b: (a is None and b is None) or (
            a is not None and b is not None and a.shape == b.shape and bool(np.all(a == b))
        )
        return (
            self.name == other.name
            and all(same(getattr(self, f), getattr(other, f)) for f in ("obstacles", "start_ok", "goal_ok"))
            and same(self.starts, other.starts)
            and same(self.goals, other.goals)
        )

    __hash__ = None


# ---------------------------------------------------------------------------------------------------
# Parsing and writing
# ---------------------------------------------------------------------------------------------------


def _rows_from_input(text) -> list:
    """Normalise the accepted input forms to a list of rows (each a str or a sequence of 0/1)."""
    if isinstance(text, str):
        return text.split()
    if isinstance(text, np.ndarray):
        if text.ndim != 2:
            raise ValueError(f"a map array must be 2-D, got shape {text.shape}")
        return [list(r) for r in text.tolist()]
    if isinstance(text, Iterable):
        rows = list(text)
        if all(isinstance(r, str) for r in rows):
            # A list of row strings; a row with whitespace inside is split like POGEMA would.
            return "\n".join(rows).split()
        for r, row in enumerate(rows):
            if isinstance(row, str) or not hasattr(row, "__len__"):
                raise ValueError(f"map row {r} is {row!r}; give all rows as strings or all as sequences of 0/1")
        return rows
    raise ValueError(f"cannot parse a map from {type(text).__name__}; give a str, a list of rows or a 2-D array")


def parse_map(text, name: str | None = None) -> MapSpec:
    """Parse a POGEMA map.

    Args:
      text: a map string (rows separated by whitespace/newlines), a list of row strings, or POGEMA's
        list-of-rows of 0/1 (or bools; 1 = obstacle), or a 2-D numpy array of 0/1.
      name: optional name stored in the spec.
    Returns:
      ``MapSpec``.
    Raises:
      ValueError: empty map, ragged rows, unknown symbol (naming symbol, row and column), letter
        errors (duplicate letter, start without target or vice versa, letters mixed with ``@ $ !``).
    """
    rows = _rows_from_input(text)
    if len(rows) == 0 or all(len(r) == 0 for r in rows):
        raise ValueError(f"empty map{'' if name is None else ' ' + repr(name)}")
    width = len(rows[0])
    for r, row in enumerate(rows):
        if len(row) != width:
            raise ValueError(f"ragged map rows: row 0 has {width} cells, row {r} has {len(row)}")
    h = len(rows)
    if not isinstance(rows[0], str):
        try:
            arr = np.array(rows, dtype=float)
        except (TypeError, ValueError) as e:
            raise ValueError(f"a list-of-rows map must hold 0/1 values: {e}") from None
        bad = np.argwhere((arr != 0) & (arr != 1))
        if len(bad):
            r, c = bad[0]
            raise ValueError(f"unknown map value {rows[r][c]!r} at row {r}, col {c} (expected 0 free or 1 obstacle)")
        obstacles = arr.astype(bool)
        return MapSpec(obstacles, ~obstacles, ~obstacles, name=name)

    chars = np.array([list(row) for row in rows], dtype="<U1").reshape(h, width)
    # POGEMA accepts only ASCII letters (str.isalpha would also take non-ASCII ones).
    ascii_letter = np.vectorize(lambda s: ("a" <= s <= "z") or ("A" <= s <= "Z"), otypes=[bool])(chars)
    known = np.isin(chars, list(".#@$!")) | ascii_letter
    if not known.all():
        r, c = np.argwhere(~known)[0]
        # str(): numpy 2 reprs a numpy scalar as np.str_('?'); the message names the character itself
        raise ValueError(f"unknown map symbol {str(chars[r, c])!r} at row {r}, col {c}")
    obstacles = chars == "#"
    free = ~obstacles
    has_special = bool(np.isin(chars, list(_SPECIALS)).any())
    if has_special:
        start_ok = np.isin(chars, [".", "@"]) | ascii_letter
        goal_ok = np.isin(chars, [".", "$"]) | ascii_letter
    else:
        start_ok, goal_ok = free.copy(), free.copy()

    starts = goals = None
    if ascii_letter.any():
        if has_special:
            raise ValueError("a map cannot mix agent letters (a-z/A-Z) with '@', '$' or '!' (as in POGEMA)")
        lower, upper = {}, {}
        for r, c in np.argwhere(ascii_letter):
            ch = str(chars[r, c])
            table = lower if ch.islower() else upper
            if ch.lower() in table:
                raise ValueError(f"map letter {ch!r} appears twice (row {table[ch.lower()][0]}, col "
                                 f"{table[ch.lower()][1]} and row {r}, col {c})")
            table[ch.lower()] = (int(r), int(c))
        if set(lower) != set(upper):
            missing_t = sorted(set(lower) - set(upper))
            missing_s = sorted(set(upper) - set(lower))
            raise ValueError(
                "map letters must pair a start a-z with a target A-Z: "
                + (f"no target for {missing_t} " if missing_t else "")
                + (f"no start for {[m.upper() for m in missing_s]}" if missing_s else "")
            )
        order = sorted(lower)
        starts = np.array([lower[k] for k in order], np.int32)
        goals = np.array([upper[k] for k in order], np.int32)
    return MapSpec(obstacles, start_ok, goal_ok, name=name, starts=starts, goals=goals)


def write_map(spec: MapSpec | np.ndarray) -> str:
    """Inverse of ``parse_map``: rows joined by ``\\n``, no trailing newline.

    Uses ``.``/``#`` only when every free cell is eligible for both; otherwise ``.`` both, ``@``
    start-only, ``$`` goal-only, ``!`` neither. Fixed starts/goals are written as letters (at most
    26 agents). ``parse_map(write_map(s)) == s`` (name aside) for every spec, and
    ``write_map(parse_map(t)) == t`` for canonical strings ``t``.

    Args:
      spec: a ``MapSpec`` or an (H, W) bool obstacle array.
    """
    if not isinstance(spec, MapSpec):
        obstacles = np.asarray(spec, dtype=bool)
        spec = MapSpec(obstacles, ~obstacles, ~obstacles)
    chars = np.full(spec.shape, ".", dtype="<U1")
    chars[spec.obstacles] = "#"
    if spec.has_eligibility:
        if spec.starts is not None:
            raise ValueError("cannot write fixed agent letters on a map with start/goal eligibility (POGEMA forbids it)")
        free = ~spec.obstacles
        chars[free & spec.start_ok & ~spec.goal_ok] = "@"
        chars[free & ~spec.start_ok & spec.goal_ok] = "$"
        chars[free & ~spec.start_ok & ~spec.goal_ok] = "!"
    if spec.starts is not None:
        n = len(spec.starts)
        if n > 26:
            raise ValueError(f"at most 26 lettered agents can be written, got {n}")
        cells = [tuple(p) for p in spec.starts.tolist()] + [tuple(p) for p in spec.goals.tolist()]
        if len(set(cells)) != len(cells):
            raise ValueError("fixed starts/goals overlap; they cannot be written as letters")
        for i, ((sr, sc), (gr, gc)) in enumerate(zip(spec.starts.tolist(), spec.goals.tolist())):
            chars[sr, sc] = chr(ord("a") + i)
            chars[gr, gc] = chr(ord("A") + i)
    return "\n".join("".join(row) for row in chars.tolist())


# ---------------------------------------------------------------------------------------------------
# Loaders
# ---------------------------------------------------------------------------------------------------


def load_maps_yaml(path: str | Path, validate: bool = True) -> dict[str, str]:
    """Read a pogema-toolbox ``maps.yaml`` (``name: |- <block string>``).

    Args:
      path: file path.
      validate: parse every map, so a bad map raises here naming it.
    Returns:
      dict name -> map string (file order). List-of-rows values are joined into strings.
    """
    import yaml

    with open(path) as f:
        data = yaml.safe_load(f)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of map name -> map string, got {type(data).__name__}")
    out = {}
    for name, value in data.items():
        if isinstance(value, list) and all(isinstance(r, str) for r in value):
            value = "\n".join(value)
        if not isinstance(value, str):
            raise ValueError(f"{path}: map {name!r} is a {type(value).__name__}, expected a string")
        if validate:
            try:
                parse_map(value)
            except ValueError as e:
                raise ValueError(f"{path}: map {name!r}: {e}") from None
        out[str(name)] = value
    return out


_MOVINGAI_FREE = frozenset(".GS")  # G ground; S swamp (passable in MovingAI, free for grid agents)
_MOVINGAI_OBSTACLE = frozenset("@OTW")  # @/O out of bounds, T trees, W water (not passable from land)


def load_movingai_map(path: str | Path, remove_border: bool = False) -> str:
    """Read a MovingAI ``.map`` file (header ``type``/``height``/``width``/``map``) as a map string.

    ``.`` and ``G`` -> free, ``S`` (swamp) -> free; ``@``, ``O``, ``T`` and ``W`` (water) -> obstacle.
    pogema-toolbox's ``map_to_grid`` differs: it treats everything but ``@ O T`` as free (so ``W`` is
    free there) and drops a one-cell border by default; ``remove_border=True`` drops the border too.

    Raises:
      ValueError: malformed header, row count/width not matching the header, unknown symbol.
    """
    lines = Path(path).read_text().splitlines()
    header = {}
    i = 0
    while i < len(lines) and lines[i].strip().lower() != "map":
        parts = lines[i].split()
        if len(parts) == 2:
            header[parts[0].lower()] = parts[1]
        elif parts:
            raise ValueError(f"{path}: malformed MovingAI header line {i}: {lines[i]!r}")
        i += 1
    if i == len(lines):
        raise ValueError(f"{path}: MovingAI header has no 'map' line")
    try:
        height, width = int(header["height"]), int(header["width"])
    except (KeyError, ValueError):
        raise ValueError(f"{path}: MovingAI header needs integer 'height' and 'width', got {header}") from None
    rows = [ln.rstrip("\r\n") for ln in lines[i + 1 :]]
    while rows and rows[-1].strip() == "":
        rows.pop()
    if len(rows) != height:
        raise ValueError(f"{path}: header says height {height}, file has {len(rows)} map rows")
    out = []
    for r, row in enumerate(rows):
        if len(row) != width:
            raise ValueError(f"{path}: row {r} has {len(row)} cells, header says width {width}")
        line = []
        for c, ch in enumerate(row):
            if ch in _MOVINGAI_FREE:
                line.append(".")
            elif ch in _MOVINGAI_OBSTACLE:
                line.append("#")
            else:
                raise ValueError(f"{path}: unknown MovingAI symbol {ch!r} at row {r}, col {c}")
        out.append("".join(line))
    if remove_border:
        if height < 3 or width < 3:
            raise ValueError(f"{path}: a {height}x{width} map has no interior to keep")
        out = [row[1:-1] for row in out[1:-1]]
    return "\n".join(out)


# ---------------------------------------------------------------------------------------------------
# Generators
# ---------------------------------------------------------------------------------------------------


def _check_size(height, width):
    for n, v in (("height", height), ("width", width)):
        if int(v) != v or v < 1:
            raise ValueError(f"{n} must be a positive integer, got {v!r}")


def _grid_to_str(obstacles: np.ndarray) -> str:
    return "\n".join("".join("#" if v else "." for v in row) for row in obstacles.tolist())


def random_map(seed: int, height: int, width: int, density: float, method: str = "exact") -> str:
    """Random obstacle map, deterministic in ``seed``.

    Args:
      seed: int seed of ``numpy.random.default_rng``.
      height, width: map size.
      density: obstacle fraction in [0, 1].
      method: ``"exact"`` (pogema-toolbox ``generate_map``: exactly ``int(H * W * density)``
        obstacles; the benchmark's generator) or ``"bernoulli"`` (POGEMA's own
        ``generate_obstacles``: each cell an obstacle with probability ``density``).
    Returns:
      map string of ``.``/``#``.
    """
    _check_size(height, width)
    if not 0.0 <= density <= 1.0:
        raise ValueError(f"density must be in [0, 1], got {density}")
    if method == "exact":
        return _grid_to_str(_tb.random_obstacles(seed, int(width), int(height), density))
    if method == "bernoulli":
        grid = np.random.default_rng(seed).binomial(1, density, (int(height), int(width)))
        return _grid_to_str(grid.astype(bool))
    raise ValueError(f"unknown random_map method {method!r}; use 'exact' or 'bernoulli'")


def maze_map(
    seed: int,
    height: int,
    width: int,
    density: float = 0.5,
    wall_components: int = 4,
    go_straight: float = 0.8,
) -> str:
    """PRIMAL2 / pogema-toolbox corridor maze of exactly (height, width), deterministic in ``seed``.

    The algorithm is pogema-toolbox's ``MazeGenerator.generate_maze`` (from PRIMAL2): for odd sides
    the result is byte-identical to the toolbox; the toolbox rounds even sides up to the next odd
    number, and here the extra last row/column is cropped.

    Args:
      density: PRIMAL2's obstacle-density parameter in [0, 1]: it sets the number of wall seeds,
        ``int((H'+2)(W'+2) * density // wall_components)``. The realised obstacle fraction grows
        monotonically with it and saturates (about 0.30 at 0.3, 0.42 at 0.8 on 40x40 with 4
        components; see docs/maps.md). The paper's PRIMAL2 "dense maze" setting is 40x40 with
        density 0.3..0.8.
      wall_components: segments each wall seed grows (>= 1).
      go_straight: weight of continuing in the same direction, in [0, 1].
    Returns:
      map string of ``.``/``#``.
    """
    _check_size(height, width)
    if not 0.0 <= density <= 1.0:
        raise ValueError(f"density must be in [0, 1], got {density}")
    if int(wall_components) != wall_components or wall_components < 1:
        raise ValueError(f"wall_components must be a positive integer, got {wall_components!r}")
    if not 0.0 <= go_straight <= 1.0:
        raise ValueError(f"go_straight must be in [0, 1], got {go_straight}")
    grid = _tb.maze_obstacles(int(width), int(height), density, int(wall_components), go_straight, seed)
    return _grid_to_str(grid[: int(height), : int(width)])


def warehouse_map(
    shelf_rows: int = 8,
    shelves_per_row: int = 3,
    shelf_width: int = 10,
    shelf_height: int = 1,
    shelf_gap: int = 1,
    aisle_height: int = 1,
    start_columns: int = 2,
    start_width: int = 2,
) -> str:
    """Warehouse layout with shelf blocks, aisles, and start/goal zones (fully deterministic).

    Layout (defaults give the MAPF-GPT benchmark ``wfi_warehouse``, 33x46: 192 ``@``, 480 ``$``,
    240 ``#``, 606 ``!``):

    * ``shelf_rows`` rows of ``shelves_per_row`` shelf blocks (``#``), each ``shelf_height`` x
      ``shelf_width``, separated by ``shelf_gap`` free columns;
    * the row directly above and below every shelf block holds goal cells (``$``, pick faces);
    * ``aisle_height`` free rows (``!``) above, between and below the shelf bands;
    * a start zone on each side: a free column, then ``start_columns`` lanes of ``start_width``
      start columns (``@``) each followed by a free column; starts fill every non-aisle row.

    All other cells are ``!`` (free, neither start- nor goal-eligible), so sampled tasks start in
    the side zones and end at shelves, as in the benchmark.
    """
    params = dict(shelf_rows=shelf_rows, shelves_per_row=shelves_per_row, shelf_width=shelf_width,
                  shelf_height=shelf_height, start_columns=start_columns, start_width=start_width)
    for k, v in params.items():
        if int(v) != v or v < 1:
            raise ValueError(f"warehouse {k} must be a positive integer, got {v!r}")
    for k, v in (("shelf_gap", shelf_gap), ("aisle_height", aisle_height)):
        if int(v) != v or v < 1:
            raise ValueError(f"warehouse {k} must be a positive integer, got {v!r}")
    band = shelf_height + 2  # goal row, shelf rows, goal row
    height = aisle_height * (shelf_rows + 1) + shelf_rows * band
    side = 1 + start_columns * (start_width + 1)
    middle = shelves_per_row * shelf_width + (shelves_per_row - 1) * shelf_gap
    width = 2 * side + middle
    g = np.full((height, width), "!", dtype="<U1")

    band_rows = np.zeros(height, bool)
    for b in range(shelf_rows):
        top = aisle_height * (b + 1) + b * band
        band_rows[top : top + band] = True
        for s in range(shelves_per_row):
            c0 = side + s * (shelf_width + shelf_gap)
            g[top, c0 : c0 + shelf_width] = "$"
            g[top + 1 : top + 1 + shelf_height, c0 : c0 + shelf_width] = "#"
            g[top + 1 + shelf_height, c0 : c0 + shelf_width] = "$"
    start_cols = [1 + lane * (start_width + 1) + k for lane in range(start_columns) for k in range(start_width)]
    start_cols = start_cols + [width - 1 - c for c in start_cols]
    g[np.ix_(band_rows, start_cols)] = "@"
    return "\n".join("".join(row) for row in g.tolist())


def largest_component(obstacles) -> np.ndarray:
    """(H, W) bool obstacles with every free cell outside the largest 4-connected free component made
    an obstacle (ties: the component reached first in row-major order)."""
    return _p2.largest_component_only(obstacles)


def primal2_maze_map(
    seed: int,
    env_size=40,
    wall_components=(1, 21),
    obstacle_density=(0.3, 0.8),
    go_straight: float = 0.8,
    *,
    connected: bool = True,
    border: bool = True,
) -> str:
    """PRIMAL2's ``Map_Generator.maze_generator`` (branch ``main``), ported draw for draw.

    The map equals the official ``np.random.seed(seed); maze_generator(env_size, wall_components,
    obstacle_density, go_straight)()[0]`` (obstacles -1) cell for cell; scalar arguments mean the
    official ``(x, x)`` ranges. A fresh generator is built per seed, so ``num_components`` (drawn once
    at construction) is drawn per map here; use ``Primal2MazeGenerator`` for the official stream of
    several maps from one generator.

    Args:
      seed: int in [0, 2**32 - 1], seeds ``numpy.random.RandomState`` (the official global state).
      env_size: world size w (int, or inclusive (min, max) with min >= 6); the side is
        ``2 * (w // 2) + 3``, a 1-cell obstacle border included: w = 40 gives 43x43.
      wall_components: segments per wall seed (int or inclusive range, >= 0), drawn once. The
        default is PRIMAL2's training range.
      obstacle_density: density parameter d (number or (low, high) in [0, 1]), d ~ U(low, high).
        The default is the STEAM paper's dense-maze range. The realised obstacle fraction saturates
        near 0.35-0.43 (docs/maps.md).
      go_straight: probability of continuing straight, in [0, 1].
      connected: keep only the largest 4-connected free component (other free cells become
        obstacles), as PRIMAL2's reference scenes did. The official code never checks, but its mazes
        are connected by construction (walls grow only onto free even cells, so they form a forest
        attached to the border and enclose nothing; tested), so this guard changes no map. Default
        True, so an evaluation map is guaranteed to be one component.
      border: keep the official 1-cell obstacle border (default; PRIMAL2 observes on it). False
        drops it (the (S-2)x(S-2) interior; out-of-map cells act as obstacles in the env anyway).
    Returns:
      map string of ``.``/``#``.
    """
    gen = Primal2MazeGenerator(seed, env_size=env_size, wall_components=wall_components,
                               obstacle_density=obstacle_density, go_straight=go_straight)
    if not isinstance(connected, (bool, np.bool_)) or not isinstance(border, (bool, np.bool_)):
        raise ValueError(f"connected and border must be bools, got {connected!r}, {border!r}")
    grid = gen()
    if connected:
        grid = _p2.largest_component_only(grid)
    if not border:
        grid = grid[1:-1, 1:-1]
    return _grid_to_str(grid)


# ---------------------------------------------------------------------------------------------------
# Benchmark maps and eval grids (MAPF-GPT eval_configs 01-random, 02-mazes, 03-warehouse)
# ---------------------------------------------------------------------------------------------------

BENCHMARK_SETS = ("random", "mazes", "warehouse")
_SET_ALIASES = {"random": "random", "01-random": "random", "mazes": "mazes", "02-mazes": "mazes",
                "maze": "mazes", "warehouse": "warehouse", "03-warehouse": "warehouse"}


def _set_name(name: str) -> str:
    try:
        return _SET_ALIASES[name]
    except KeyError:
        raise ValueError(f"unknown benchmark set {name!r}; use one of {sorted(_SET_ALIASES)}") from None


@functools.lru_cache(maxsize=None)
def _benchmark_items(which: str) -> tuple[tuple[str, str], ...]:
    if which in ("random", "mazes"):
        kind = {"random": "random", "mazes": "maze"}[which]
        return tuple((f"validation-{which}-seed-{seed:03d}", _grid_to_str(_tb.benchmark_obstacles(kind, seed)))
                     for seed in range(128))
    return (("wfi_warehouse", warehouse_map()),)


def benchmark_maps(name: str) -> dict[str, str]:
    """The MAPF-GPT benchmark maps, regenerated (no file reads), equal to its ``maps.yaml`` files.

    Args:
      name: ``"random"`` (128 ``validation-random-seed-NNN``), ``"mazes"`` (128
        ``validation-mazes-seed-NNN``) or ``"warehouse"`` (``wfi_warehouse``); the eval-config
        names ``"01-random"``, ``"02-mazes"``, ``"03-warehouse"`` are accepted too.
    Returns:
      a fresh dict name -> map string (generation is cached).
    """
    return dict(_benchmark_items(_set_name(name)))


def benchmark_eval_config(name: str) -> dict:
    """The evaluation grid of a MAPF-GPT ``eval_configs`` set, as plain data.

    Every (map, num_agents, seed) triple is one episode, built as
    ``GridConfig(map=maps[map_name], num_agents=N, seed=seed, on_target, collision_system,
    obs_radius, max_episode_steps)``.

    Returns:
      dict with ``name``, ``maps`` (tuple of map names, see ``benchmark_maps``), ``num_agents``,
      ``seeds``, ``max_episode_steps`` (tuples/ints), ``on_target='nothing'``,
      ``collision_system='soft'``, ``observation_type='MAPF'``, ``obs_radius=5``.
    """
    which = _set_name(name)
    common = dict(on_target="nothing", collision_system="soft", observation_type="MAPF", obs_radius=5,
                  max_episode_steps=128)
    if which == "random":
        return dict(name="01-random", maps=tuple(f"validation-random-seed-{s:03d}" for s in range(128)),
                    num_agents=(8, 16, 24, 32, 48, 64), seeds=(0,), **common)
    if which == "mazes":
        return dict(name="02-mazes", maps=tuple(f"validation-mazes-seed-{s:03d}" for s in range(128)),
                    num_agents=(8, 16, 24, 32, 48, 64), seeds=(0,), **common)
    return dict(name="03-warehouse", maps=("wfi_warehouse",), num_agents=(32, 64, 96, 128, 160, 192),
                seeds=tuple(range(128)), **common)


# ---------------------------------------------------------------------------------------------------
# Input checks (host side, before anything is jitted)
# ---------------------------------------------------------------------------------------------------


def as_obstacles(obstacles) -> np.ndarray:
    """A non-empty (H, W) grid of bool or 0/1 (True = obstacle) as bool; else a ValueError."""
    obs = np.asarray(obstacles)
    if obs.ndim != 2 or obs.size == 0:
        raise ValueError(f"obstacles must be a non-empty (H, W) array, got shape {obs.shape}")
    if obs.dtype != bool:
        if not np.isin(obs, (0, 1)).all():
            raise ValueError("obstacles must be bool (True = obstacle) or 0/1")
        obs = obs.astype(bool)
    return obs


def integer_cells(name: str, cells) -> np.ndarray:
    """``cells`` as int64, refused (ValueError naming ``name``) unless every value is a whole number."""
    a = np.asarray(cells)
    if a.size and not np.issubdtype(a.dtype, np.integer):
        f = np.asarray(a, np.float64)
        if not (np.isfinite(f).all() and (f == np.round(f)).all()):
            raise ValueError(f"{name} must hold integer (row, col) cells")
    return a.astype(np.int64)


def check_cells(obstacles: np.ndarray, cells: np.ndarray, name: str, *, label=None, free: bool = True) -> None:
    """Integer cells (..., 2) lie inside the (H, W) map and, with ``free``, not on an obstacle; else a
    ValueError naming the first bad one as ``label(k)`` (k: its flat index; default ``name[k]``)."""
    h, w = obstacles.shape
    flat = np.asarray(cells).reshape(-1, 2)
    who = label or (lambda k: f"{name}[{k}]")
    outside = (flat[:, 0] < 0) | (flat[:, 0] >= h) | (flat[:, 1] < 0) | (flat[:, 1] >= w)
    if outside.any():
        k = int(np.argmax(outside))
        raise ValueError(f"{who(k)} = {flat[k].tolist()} is outside the {h}x{w} map")
    blocked = obstacles[flat[:, 0], flat[:, 1]] if free else np.zeros(len(flat), bool)
    if blocked.any():
        k = int(np.argmax(blocked))
        raise ValueError(f"{who(k)} = {flat[k].tolist()} is on an obstacle")


# ---------------------------------------------------------------------------------------------------
# Padding
# ---------------------------------------------------------------------------------------------------


def pad_obstacles(obstacles, shape: Sequence[int]) -> np.ndarray:
    """Pad an (H, W) grid on the bottom/right with obstacles to ``shape`` (coordinates unchanged).

    Returns (shape[0], shape[1]) numpy bool. Raises ValueError if ``shape`` is smaller than the grid.
    """
    obstacles = np.asarray(obstacles, dtype=bool)
    if obstacles.ndim != 2:
        raise ValueError(f"obstacles must be (H, W), got shape {obstacles.shape}")
    h, w = (int(s) for s in shape)
    if h < obstacles.shape[0] or w < obstacles.shape[1]:
        raise ValueError(f"cannot pad a {obstacles.shape[0]}x{obstacles.shape[1]} grid to smaller shape {h}x{w}")
    return np.pad(obstacles, ((0, h - obstacles.shape[0]), (0, w - obstacles.shape[1])), constant_values=True)


def stack_grids(grids: Sequence) -> np.ndarray:
    """Stack (H_i, W_i) obstacle grids (arrays, or MapSpecs) into (B, Hmax, Wmax) bool, obstacle-padded."""
    grids = [g.obstacles if isinstance(g, MapSpec) else np.asarray(g, dtype=bool) for g in grids]
    if not grids:
        raise ValueError("stack_grids needs at least one grid")
    for i, g in enumerate(grids):
        if g.ndim != 2:
            raise ValueError(f"grid {i} must be (H, W), got shape {g.shape}")
    hmax = max(g.shape[0] for g in grids)
    wmax = max(g.shape[1] for g in grids)
    return np.stack([pad_obstacles(g, (hmax, wmax)) for g in grids])
