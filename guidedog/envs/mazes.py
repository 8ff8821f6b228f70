"""Generated maze layouts: labmaze rooms and corridors on the 20 x 20 grid, a training stream, held-out sets.

``generate(seed, **knobs)`` runs DeepMind Lab's maze generator (``labmaze.RandomMaze``) on a grid of 1-cell
corridors ("lanes") and 1-cell walls, and maps it onto our 0.5 m cells with every lane ``corridor_width`` cells
wide and every wall one cell thick; then it picks a start and a goal at least ``min_distance`` metres apart
along the free cells (BFS) and, with ``pedestrians=k``, k pedestrian loops that cross the A* route. The result is
written as a text map and parsed by :meth:`Layout.from_text`, so a generated layout passes exactly the
validation a hand-written map does. See docs/mazes.md.

Seeds: ``generate`` takes any int in ``[0, 2**63)``. The training stream (:func:`stream`) draws its seeds from
``TRAINING_SEEDS = [0, 2**32)``; the held-out sets use seeds from ``HELDOUT_FIRST_SEED = 2**32`` up, and every
labmaze seed a training seed leads to is even, every one a held-out seed leads to odd, so the two never run the
same labmaze maze. The held-out sets are stored as text maps in ``maps/heldout_static/`` and
``maps/heldout_dynamic/`` (labmaze's C++ shuffles differ between libstdc++ and libc++, so the stored files, not
a regeneration, are what every machine evaluates on).

This module is part of the torch-free world.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import itertools
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import labmaze
import numpy as np

from guidedog.envs.layout import FREE, GOAL, START, WALL, Layout, LayoutError

GRID = (20, 20)  # the world's grid (rows, cols) of 0.5 m cells; generated mazes sit inside it
CELL_SIZE = 0.5
TRAINING_SEEDS = range(0, 2**32)  # the seeds stream() draws from
HELDOUT_FIRST_SEED = 2**32  # seeds from here on are never drawn for training
MAX_SEED = 2**63
DEAD_ENDS = ("keep", "fill", "open")
START_CLEARANCE = 1.0  # metres from the start to every pedestrian loop (the world spawns people >= 0.8 m away)
LINE_CELLS = (3, 8)  # a back-and-forth pedestrian line spans 3-8 cells (1.5-4 m)
RECT_CELLS = (2, 6)  # a pedestrian rectangle spans 2-6 cells a side, at least 6 cells around
_MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))
_MAPS_DIR = Path(__file__).parent / "maps"


@dataclass(frozen=True)
class MazeKnobs:
    """What :func:`generate` varies; every value is checked when made (a bad one is a :class:`LayoutError`).

    size: the maze's extent in cells, ``rows`` or ``(rows, cols)``, outer wall included (at most the 20 x 20
    grid; a smaller maze sits in its middle, walled in). corridor_width: cells per lane (>= 2; lanes left over
    by the division are one cell wider). max_rooms, room_min_size, room_max_size: labmaze's rooms, sizes in
    labmaze units (lanes plus the walls between them, rounded down to odd: a room of 3 is two lanes, 5 cells
    here). dead_ends: ``keep`` (labmaze's full maze), ``fill`` (labmaze's ``simplify``: dead-end corridors
    become wall, leaving rooms joined by corridors; needs 2+ rooms) or ``open`` (each dead end knocked through
    into a neighbouring lane: no dead ends, more loops). extra_connections: labmaze's probability of extra
    doors between regions (loops). pedestrians: loops crossing the route, walked at speeds drawn from within
    ``pedestrian_speed`` (m/s). min_distance: metres (geodesic) between start and goal. retries: labmaze mazes
    tried before giving up.
    """

    size: int | tuple[int, int] = GRID
    corridor_width: int = 2
    max_rooms: int = 3
    room_min_size: int = 3
    room_max_size: int = 5
    dead_ends: str = "keep"
    extra_connections: float = 0.0
    pedestrians: int = 0
    pedestrian_speed: tuple[float, float] = (0.5, 1.2)
    min_distance: float = 6.0
    retries: int = 20
    _lanes: tuple[int, int] = field(init=False, repr=False, compare=False)

    @classmethod
    def make(cls, knobs: dict) -> MazeKnobs:
        names = [f.name for f in dataclasses.fields(cls) if f.init]
        unknown = sorted(set(knobs) - set(names))
        if unknown:
            raise LayoutError(f"unknown maze knob(s) {unknown}; the knobs are {', '.join(names)}")
        return cls(**knobs)

    def __post_init__(self):
        def bad(what: str):
            raise LayoutError(f"maze knob {what}")

        size = self.size
        if isinstance(size, int | np.integer) and not isinstance(size, bool):
            size = (int(size), int(size))
        if not (isinstance(size, tuple | list) and len(size) == 2 and all(_is_int(s) for s in size)):
            bad(f"size must be an int or (rows, cols), got {self.size!r}")
        size = (int(size[0]), int(size[1]))
        object.__setattr__(self, "size", size)
        w = self.corridor_width
        if not (_is_int(w) and w >= 2):
            bad(f"corridor_width must be an int >= 2 cells, got {w!r}")
        smallest = 2 * (w + 1) + 1  # two lanes and three walls
        if smallest > min(GRID):
            bad(f"corridor_width={w} is too wide: two lanes and their walls need {smallest} cells, the grid has "
                f"{GRID}")
        if not all(smallest <= s <= g for s, g in zip(size, GRID)):
            bad(f"size {size} must be at least {smallest} cells (two lanes of corridor_width={w} and their walls) "
                f"and at most the grid {GRID} in each direction")
        lanes = tuple((s - 1) // (w + 1) for s in size)
        object.__setattr__(self, "_lanes", lanes)
        if not (_is_int(self.max_rooms) and self.max_rooms >= 0):
            bad(f"max_rooms must be an int >= 0, got {self.max_rooms!r}")
        lo, hi = self.room_min_size, self.room_max_size
        if not (_is_int(lo) and _is_int(hi) and 3 <= lo <= hi):
            bad(f"room sizes must be ints with 3 <= room_min_size <= room_max_size, got {lo!r}, {hi!r}")
        if self.max_rooms and hi > 2 * min(lanes) - 1:
            bad(f"room_max_size={hi} does not fit {min(lanes)} lanes (at most {2 * min(lanes) - 1} labmaze units)")
        if self.dead_ends not in DEAD_ENDS:
            bad(f"dead_ends must be one of {' | '.join(DEAD_ENDS)}, got {self.dead_ends!r}")
        if self.dead_ends == "fill" and self.max_rooms < 2:
            bad("dead_ends='fill' needs max_rooms >= 2 (a maze with its dead ends filled is its rooms and the "
                "corridors between them)")
        if not (_is_number(self.extra_connections) and 0 <= self.extra_connections <= 1):
            bad(f"extra_connections must be a probability in [0, 1], got {self.extra_connections!r}")
        if not (_is_int(self.pedestrians) and self.pedestrians >= 0):
            bad(f"pedestrians must be an int >= 0, got {self.pedestrians!r}")
        speed = self.pedestrian_speed
        if not (isinstance(speed, tuple | list) and len(speed) == 2 and all(_is_number(v) for v in speed)
                and 0 < speed[0] <= speed[1]):
            bad(f"pedestrian_speed must be (lo, hi) m/s with 0 < lo <= hi, got {speed!r}")
        object.__setattr__(self, "pedestrian_speed", (float(speed[0]), float(speed[1])))
        if not (_is_number(self.min_distance) and self.min_distance >= 0):
            bad(f"min_distance must be >= 0 metres, got {self.min_distance!r}")
        if not (_is_int(self.retries) and self.retries >= 1):
            bad(f"retries must be an int >= 1, got {self.retries!r}")
        for key, kind in (("corridor_width", int), ("max_rooms", int), ("room_min_size", int),
                          ("room_max_size", int), ("extra_connections", float), ("pedestrians", int),
                          ("min_distance", float), ("retries", int)):
            object.__setattr__(self, key, kind(getattr(self, key)))  # numpy scalars too: names hash plain values

    def changed(self) -> dict:
        """The knobs that differ from the defaults (``retries`` left out: it changes no layout it finds)."""
        default = MazeKnobs()
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.init and f.name != "retries" and getattr(self, f.name) != getattr(default, f.name)}


def _is_int(v) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool) and np.isfinite(v)


# ---------------------------------------------------------------------------------------------------- generate
def generate(seed: int, *, name: str | None = None, **knobs) -> Layout:
    """The layout of maze ``seed`` (an int in ``[0, 2**63)``) with the given :class:`MazeKnobs`.

    The same seed and knobs give the same layout (named ``gen_s<seed>``, plus a tag of the changed knobs)
    wherever labmaze's C++ uses the same standard library (libstdc++: every Linux wheel). Raises
    :class:`LayoutError` naming the problem when the knobs are bad or no maze meeting them turns up within
    ``retries`` labmaze mazes.
    """
    k = MazeKnobs.make(knobs)
    if not (_is_int(seed) and 0 <= seed < MAX_SEED):
        raise LayoutError(f"maze seed must be an int in [0, 2**63), got {seed!r}")
    seed = int(seed)
    name = name or default_name(seed, k)
    rng = _rng(seed)
    parity = 0 if seed in TRAINING_SEEDS else 1
    longest = 0.0
    for _ in range(k.retries):
        lab_seed = 2 * int(rng.randint(0, 2**30)) + parity
        walls = _maze_walls(lab_seed, k, rng)
        if walls is None:
            continue
        ends, far = _start_goal(walls, k.min_distance, rng)
        longest = max(longest, far)
        if ends is None:
            continue
        text = _text_map(walls, *ends)
        layout = Layout.from_text(text, name=name, shape=GRID, cell_size=CELL_SIZE)
        if not k.pedestrians:
            return layout
        lines = _pedestrian_lines(layout, k, rng)
        if lines is None:
            continue
        walking = Layout.from_text(text + "".join(lines), name=name, shape=GRID, cell_size=CELL_SIZE)
        walking.share_route(layout)  # the same walls, start and goal: the A* route found above
        return walking
    if longest < k.min_distance:
        raise LayoutError(f"maze seed {seed}: no start and goal {k.min_distance:g} m apart (geodesic) in "
                          f"{k.retries} mazes; the farthest found was {longest:g} m: lower min_distance or "
                          f"enlarge the maze")
    raise LayoutError(f"maze seed {seed}: could not place {k.pedestrians} pedestrian loops crossing the route "
                      f"(apart from each other and {START_CLEARANCE:g} m from the start) in {k.retries} mazes: "
                      f"lower pedestrians or raise min_distance")


def default_name(seed: int, knobs: MazeKnobs | None = None) -> str:
    """``gen_s<seed>``, with ``_<6 hex>`` of the changed knobs when there are any (so names tell mazes apart)."""
    changed = (knobs or MazeKnobs()).changed()
    if not changed:
        return f"gen_s{seed}"
    tag = hashlib.sha256(repr(sorted(changed.items())).encode()).hexdigest()[:6]
    return f"gen_s{seed}_{tag}"


def _rng(seed: int) -> np.random.RandomState:
    # RandomState's streams are frozen across numpy versions (Generator's may change): same seed, same maze
    return np.random.RandomState(np.array([seed & 0xFFFFFFFF, seed >> 32, 0x6D617A65], dtype=np.uint32))


def _maze_walls(lab_seed: int, k: MazeKnobs, rng: np.random.RandomState) -> np.ndarray | None:
    """The wall grid (GRID, bool) of one labmaze maze mapped onto our cells; None if it breaks an invariant."""
    (lanes_r, lanes_c), w = k._lanes, k.corridor_width
    maze = labmaze.RandomMaze(
        height=2 * lanes_r + 1, width=2 * lanes_c + 1, max_rooms=k.max_rooms, room_min_size=k.room_min_size,
        room_max_size=k.room_max_size, extra_connection_probability=float(k.extra_connections),
        simplify=k.dead_ends == "fill", random_seed=lab_seed,
    )
    free = np.asarray(maze.entity_layer) != "*"
    if k.dead_ends == "open":
        free = open_dead_ends(free, rng)
    rows = _block_sizes(lanes_r, w, k.size[0], rng)
    cols = _block_sizes(lanes_c, w, k.size[1], rng)
    free = np.repeat(np.repeat(free, rows, axis=0), cols, axis=1)
    walls = np.ones(GRID, dtype=bool)
    r0, c0 = (GRID[0] - k.size[0]) // 2, (GRID[1] - k.size[1]) // 2
    walls[r0 : r0 + k.size[0], c0 : c0 + k.size[1]] = ~free
    if not (~walls).any() or narrowest_corridor(walls) < w:
        return None  # labmaze broke its lane structure (never seen with room sizes >= 3): try another maze
    return walls


def _block_sizes(lanes: int, width: int, extent: int, rng: np.random.RandomState) -> np.ndarray:
    """Cells per labmaze row (or column): walls 1, lanes ``width``; the cells left over widen random lanes."""
    sizes = np.ones(2 * lanes + 1, dtype=np.int64)
    sizes[1::2] = width
    spare = extent - int(sizes.sum())
    order = rng.permutation(lanes)
    for i in range(spare):
        sizes[2 * order[i % lanes] + 1] += 1
    return sizes


def open_dead_ends(free: np.ndarray, rng: np.random.RandomState) -> np.ndarray:
    """A labmaze grid (True = open) with every dead-end lane cell knocked through into a neighbouring lane.

    A dead end is a lane cell (odd row and column) with one open side; the wall opposite its way in is opened
    when a lane lies behind it, else a random other side that leads to a lane.
    """
    free = free.copy()
    rows, cols = free.shape
    lane_cells = [(r, c) for r in range(1, rows - 1, 2) for c in range(1, cols - 1, 2)]
    for i in rng.permutation(len(lane_cells)):
        r, c = lane_cells[i]
        if not free[r, c]:
            continue
        exits = [(dr, dc) for dr, dc in _MOVES if free[r + dr, c + dc]]
        if len(exits) != 1:
            continue
        options = [(dr, dc) for dr, dc in _MOVES
                   if not free[r + dr, c + dc] and 0 < r + 2 * dr < rows - 1 and 0 < c + 2 * dc < cols - 1
                   and free[r + 2 * dr, c + 2 * dc]]
        if not options:
            continue
        straight = (-exits[0][0], -exits[0][1])
        dr, dc = straight if straight in options else options[rng.randint(len(options))]
        free[r + dr, c + dc] = True
    return free


def dead_ends(free: np.ndarray) -> list[tuple[int, int]]:
    """The dead-end lane cells of a labmaze grid (True = open): lane cells with exactly one open side."""
    rows, cols = free.shape
    return [(r, c) for r in range(1, rows - 1, 2) for c in range(1, cols - 1, 2)
            if free[r, c] and sum(bool(free[r + dr, c + dc]) for dr, dc in _MOVES) == 1]


def narrowest_corridor(walls: np.ndarray, limit: int = 8) -> int:
    """The largest ``w`` (up to ``limit``) such that every free cell lies in a free ``w`` x ``w`` square.

    This is how wide (in cells) the narrowest passage is: 2 means a robot always has two cells side by side.
    0 when there is no free cell.
    """
    free = ~np.asarray(walls, dtype=bool)
    if not free.any():
        return 0
    best = 0
    for w in range(1, limit + 1):
        if not _covered(free, w)[free].all():
            break
        best = w
    return best


def _covered(free: np.ndarray, w: int) -> np.ndarray:
    """Cells inside some all-free ``w`` x ``w`` square."""
    rows, cols = free.shape
    if w > rows or w > cols:
        return np.zeros_like(free)
    s = np.pad(free.astype(np.int64), ((1, 0), (1, 0))).cumsum(0).cumsum(1)
    squares = (s[w:, w:] - s[:-w, w:] - s[w:, :-w] + s[:-w, :-w]) == w * w  # top-left corners
    t = np.pad(squares.astype(np.int64), ((w, w - 1), (w, w - 1))).cumsum(0).cumsum(1)
    # a cell is covered if a square's top-left corner lies in the w x w window above-left of it
    window = t[w:, w:] - t[:-w, w:] - t[w:, :-w] + t[:-w, :-w]
    return window > 0


def _bfs(walls: np.ndarray, source: tuple[int, int]) -> np.ndarray:
    """4-connected BFS distances (cells) from ``source``; inf in walls and cells it cannot reach."""
    rows, cols = walls.shape
    width = cols + 2  # on a wall-padded, flattened grid every neighbour is an index step away
    blocked = np.pad(walls, 1, constant_values=True).ravel().tolist()
    dist = [-1] * len(blocked)
    first = (source[0] + 1) * width + source[1] + 1
    dist[first] = 0
    queue = deque([first])
    steps = (-width, width, -1, 1)
    while queue:
        i = queue.popleft()
        d = dist[i] + 1
        for step in steps:
            j = i + step
            if dist[j] < 0 and not blocked[j]:
                dist[j] = d
                queue.append(j)
    out = np.array(dist, dtype=float).reshape(rows + 2, width)[1:-1, 1:-1]
    out[out < 0] = np.inf
    return out


def _start_goal(walls: np.ndarray, min_distance: float, rng: np.random.RandomState, tries: int = 8):
    """A random start and a random goal at least ``min_distance`` m from it (BFS); ``(None, farthest)`` if not
    found in ``tries`` starts."""
    free = np.argwhere(~walls)
    farthest = 0.0
    for _ in range(tries):
        start = tuple(int(v) for v in free[rng.randint(len(free))])
        metres = _bfs(walls, start) * CELL_SIZE
        reachable = np.isfinite(metres)
        farthest = max(farthest, float(metres[reachable].max()))
        goals = np.argwhere(reachable & (metres >= min_distance) & (metres > 0))
        if len(goals):
            goal = tuple(int(v) for v in goals[rng.randint(len(goals))])
            return (start, goal), farthest
    return None, farthest


def _text_map(walls: np.ndarray, start, goal) -> str:
    chars = np.where(walls, WALL, FREE).astype("<U1")
    chars[start] = START
    chars[goal] = GOAL
    return "\n".join("".join(row) for row in chars) + "\n"


# ------------------------------------------------------------------------------------------------- pedestrians
def _pedestrian_lines(layout: Layout, k: MazeKnobs, rng: np.random.RandomState, tries: int = 60):
    """``pedestrian`` lines for k loops (axis-aligned lines or rectangles through free cell centres) that each
    cross the A* route, share no cell, keep ``START_CLEARANCE`` from the start and leave the goal cell free;
    None if they do not fit."""
    route = layout.shortest_path()
    start_xy = layout.start_xy
    crossings = [c for c in route[1:-1] if np.linalg.norm(layout.cell_to_world(c) - start_xy) >= START_CLEARANCE]
    if not crossings:
        return None
    used: set = {layout.goal}
    lines = []
    for _ in range(k.pedestrians):
        for _ in range(tries):
            cell = crossings[rng.randint(len(crossings))]
            make = _line_loop if rng.uniform() < 0.5 else _rect_loop
            waypoints = make(layout.walls, cell, rng)
            if waypoints is None:
                continue
            cells = loop_cells(waypoints)
            if cells & used or _distance_to_loop(layout, waypoints, start_xy) < START_CLEARANCE:
                continue
            used |= cells
            break
        else:
            return None
        lo, hi = sorted(_speed(k.pedestrian_speed, rng) for _ in range(2))
        speed = f"{lo:g}" if lo == hi else f"{lo:g}-{hi:g}"
        lines.append(f"pedestrian {speed}: " + " ".join(f"{r},{c}" for r, c in waypoints) + "\n")
    return lines


def _speed(bounds: tuple[float, float], rng: np.random.RandomState) -> float:
    lo, hi = bounds
    return min(max(round(float(rng.uniform(lo, hi)), 1), lo), hi)


def _run(walls: np.ndarray, cell, axis: int) -> tuple[int, int]:
    """The first and last index along ``axis`` (0: rows) of the free straight run through ``cell``."""
    r, c = cell
    line = walls[:, c] if axis == 0 else walls[r, :]
    i = cell[axis]
    a, b = i, i
    while a > 0 and not line[a - 1]:
        a -= 1
    while b < len(line) - 1 and not line[b + 1]:
        b += 1
    return a, b


def _line_loop(walls: np.ndarray, cell, rng: np.random.RandomState):
    """A back-and-forth line of 3-8 free cells through ``cell`` (along a random axis), or None."""
    axis = int(rng.randint(2))
    a, b = _run(walls, cell, axis)
    span = b - a + 1
    if span < LINE_CELLS[0]:
        return None
    length = int(rng.randint(LINE_CELLS[0], min(LINE_CELLS[1], span) + 1))
    i = cell[axis]
    first = int(rng.randint(max(a, i - length + 1), min(i, b - length + 1) + 1))
    ends = [list(cell), list(cell)]
    ends[0][axis], ends[1][axis] = first, first + length - 1
    return tuple(tuple(e) for e in ends)


def _rect_loop(walls: np.ndarray, cell, rng: np.random.RandomState):
    """A rectangle of free cells (2-6 a side, 6+ around) with ``cell`` on its perimeter, or None."""
    rows, cols = walls.shape
    h, w = (int(rng.randint(RECT_CELLS[0], RECT_CELLS[1] + 1)) for _ in range(2))
    if h + w < 5:
        return None
    r, c = cell
    side = int(rng.randint(4))  # which side the cell lies on: top, bottom, left, right
    if side < 2:
        c0 = c - int(rng.randint(w))
        r0 = r if side == 0 else r - h + 1
    else:
        r0 = r - int(rng.randint(h))
        c0 = c if side == 2 else c - w + 1
    r1, c1 = r0 + h - 1, c0 + w - 1
    if r0 < 0 or c0 < 0 or r1 >= rows or c1 >= cols:
        return None
    corners = ((r0, c0), (r0, c1), (r1, c1), (r1, c0))
    if any(walls[x] for x in loop_cells(corners)):
        return None
    return corners if rng.uniform() < 0.5 else corners[::-1]


def loop_cells(waypoints) -> set[tuple[int, int]]:
    """The cells a closed loop of axis-aligned waypoint segments passes through (its last point joins its first)."""
    cells = set()
    pts = list(waypoints)
    for (r0, c0), (r1, c1) in zip(pts, pts[1:] + pts[:1]):
        n = max(abs(r1 - r0), abs(c1 - c0))
        for t in range(n + 1):
            cells.add((round(r0 + t * (r1 - r0) / max(n, 1)), round(c0 + t * (c1 - c0) / max(n, 1))))
    return cells


def _distance_to_loop(layout: Layout, waypoints, xy) -> float:
    pts = layout.cell_to_world(np.array(waypoints, dtype=float))
    a, b = pts, np.roll(pts, -1, axis=0)
    ab = b - a
    t = np.clip(((xy - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    return float(np.linalg.norm(a + t[:, None] * ab - xy, axis=-1).min())


# -------------------------------------------------------------------------------------------------------- sets
def stream_seeds(seed: int = 0) -> Iterator[int]:
    """The maze seeds of training stream ``seed``: a seeded permutation of :data:`TRAINING_SEEDS`, so no seed
    repeats within 2**32 draws and different streams do not run in step."""
    keys = np.random.RandomState(np.array([seed & 0xFFFFFFFF, seed >> 32, 0x73747265], dtype=np.uint32))
    k1, k2 = (int(v) for v in keys.randint(0, 2**32, size=2, dtype=np.int64))
    for i in itertools.count():
        yield _mix32(_mix32((i + k1) & 0xFFFFFFFF) ^ k2)


def _mix32(x: int) -> int:
    """MurmurHash3's 32-bit finaliser: a bijection of [0, 2**32) that scrambles every bit."""
    x ^= x >> 16
    x = (x * 0x85EBCA6B) & 0xFFFFFFFF
    x ^= x >> 13
    x = (x * 0xC2B2AE35) & 0xFFFFFFFF
    return x ^ (x >> 16)


def stream(seed: int = 0, **knobs) -> Iterator[Layout]:
    """An endless iterator of training layouts, ``generate(s, **knobs)`` for ``s`` in :func:`stream_seeds`."""
    if not (_is_int(seed) and 0 <= seed < MAX_SEED):
        raise LayoutError(f"stream seed must be an int in [0, 2**63), got {seed!r}")
    MazeKnobs.make(knobs)  # bad knobs fail here, not at the first next()
    return (generate(s, **knobs) for s in stream_seeds(int(seed)))


@dataclass(frozen=True)
class MazeSet:
    """A fixed evaluation set: layout i is ``generate(first_seed + i, **knobs)`` named ``<name>_<i:03d>``."""

    name: str
    first_seed: int
    count: int
    knobs: dict = field(default_factory=dict)

    @property
    def seeds(self) -> range:
        return range(self.first_seed, self.first_seed + self.count)


HELDOUT_SETS = {
    "heldout_static": MazeSet("heldout_static", HELDOUT_FIRST_SEED, 100),
    "heldout_dynamic": MazeSet("heldout_dynamic", HELDOUT_FIRST_SEED + 100_000, 100, {"pedestrians": 3}),
}


def _heldout_set(name: str) -> MazeSet:
    if name not in HELDOUT_SETS:
        raise LayoutError(f"unknown held-out set {name!r}; choose one of {', '.join(HELDOUT_SETS)}")
    return HELDOUT_SETS[name]


def heldout(name: str) -> list[Layout]:
    """The held-out evaluation set ``name`` (``heldout_static``: no pedestrians; ``heldout_dynamic``: 3 each),
    100 layouts read from the text maps stored with the package (``maps/<name>/<name>_<i:03d>.txt``)."""
    return list(_load_heldout(name))


@cache
def _load_heldout(name: str) -> tuple[Layout, ...]:
    s = _heldout_set(name)
    paths = [_MAPS_DIR / name / f"{name}_{i:03d}.txt" for i in range(s.count)]
    missing = [p.name for p in paths if not p.is_file()]
    if missing:
        raise LayoutError(f"held-out set {name!r} misses {len(missing)} text maps in {_MAPS_DIR / name} "
                          f"(first: {missing[0]}); regenerate them with generate_heldout (docs/mazes.md)")
    return tuple(Layout.from_file(p) for p in paths)


def generate_heldout(name: str) -> list[Layout]:
    """The held-out set ``name`` generated afresh from its seeds (equal to :func:`heldout` under libstdc++)."""
    s = _heldout_set(name)
    return [generate(seed, name=f"{name}_{i:03d}", **s.knobs) for i, seed in enumerate(s.seeds)]


def layouts_of(set_name: str, count: int | None = None, seed: int = 0, **knobs) -> list[tuple[int, Layout]]:
    """``(maze seed, layout)`` pairs: the first ``count`` of a held-out set (its knobs are fixed), or of the
    training stream ``seed`` with ``knobs``."""
    if set_name == "stream":
        if count is None:
            raise LayoutError("the training stream is endless: give a count (count=N)")
        seeds = stream_seeds(seed)
        MazeKnobs.make(knobs)
        return [(s, generate(s, **knobs)) for s, _ in zip(seeds, range(count))]
    s = _heldout_set(set_name)
    if knobs:
        raise LayoutError(f"the held-out sets have fixed knobs ({set_name}: {s.knobs or 'the defaults'}); "
                          f"drop {', '.join(f'{k}=' for k in knobs)} or use set=stream")
    layouts = heldout(set_name)[: s.count if count is None else count]
    return list(zip(s.seeds, layouts))


# ------------------------------------------------------------------------------------------------------ export
def export(layouts: Iterable[Layout | tuple[int, Layout]], out: str | Path, *, pictures: bool = False,
           overwrite: bool = False) -> list[Path]:
    """Write each layout as ``OUT/<name>.txt`` (a text map for ``resolve_layout`` / ``layout=FILE``), with
    ``pictures`` also ``OUT/<name>.png``, and ``OUT/index.csv`` (name, seed, start, goal, route, pedestrians).

    Items may be layouts or ``(seed, layout)`` pairs. Files already there are an error unless ``overwrite``.
    Returns the text maps' paths.
    """
    items = [item if isinstance(item, tuple) else (None, item) for item in layouts]
    out = Path(out)
    names = [layout.name for _, layout in items]
    if len(set(names)) != len(names):
        raise LayoutError("export: two layouts share a name; each becomes OUT/<name>.txt")
    targets = [out / f"{n}{ext}" for n in names for ext in ((".txt", ".png") if pictures else (".txt",))]
    taken = [p for p in [*targets, out / "index.csv"] if p.exists()]
    if taken and not overwrite:
        raise LayoutError(f"export: {len(taken)} files already exist in {str(out)!r} (first: {taken[0].name}); "
                          f"give overwrite=true or another out=")
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for _, layout in items:
        path = out / f"{layout.name}.txt"
        path.write_text(layout.to_text())
        paths.append(path)
    with open(out / "index.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["name", "seed", "start", "goal", "route_m", "pedestrians"])
        for seed, layout in items:
            writer.writerow([layout.name, "" if seed is None else seed, "{},{}".format(*layout.start),
                             "{},{}".format(*layout.goal), f"{layout.shortest_path_length():g}",
                             len(layout.pedestrians)])
    if pictures:
        for _, layout in items:
            draw_grid([layout], out / f"{layout.name}.png", cols=1)
    return paths


def draw_grid(layouts: list[Layout], path: str | Path, cols: int = 4, panel: float = 2.6, dpi: int = 72) -> Path:
    """A PNG of the layouts (walls, start, goal, A* route, pedestrian loops), ``cols`` to a row."""
    from matplotlib.figure import Figure  # no pyplot: no backend is chosen for the caller

    from guidedog.envs.draw import draw_layout

    if not layouts:
        raise LayoutError("draw_grid: no layouts to draw")
    cols = max(1, min(cols, len(layouts)))
    rows = -(-len(layouts) // cols)
    fig = Figure(figsize=(panel * cols, panel * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax in axes.ravel()[len(layouts):]:
        ax.axis("off")
    for ax, layout in zip(axes.ravel(), layouts):
        route = layout.shortest_path_length()
        draw_layout(layout, ax=ax, title=f"{layout.name}\n{route:g} m route, {len(layout.pedestrians)} people")
        ax.title.set_fontsize(7)
        ax.set_xlabel("")
        ax.set_ylabel("")
        ax.tick_params(labelsize=5)
        if ax.get_legend() is not None:
            ax.get_legend().remove()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path
