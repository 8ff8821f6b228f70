"""Text-map maze layouts: parsing, validation, grid geometry and shortest paths.

A layout is a 20 x 20 grid of 0.5 m cells (a 10 m x 10 m area): ``#`` wall, ``.`` free, ``S`` start,
``G`` goal. Pedestrian routes follow the map, one per line::

    pedestrian 0.5-1.2: 3,4 3,15 8,15

(speed range in m/s or a single speed, then the waypoint cells ``row,col`` of a closed loop). Everything is
validated on load, and every problem raises :class:`LayoutError` naming what is wrong and where.

World coordinates put the arena's centre at the origin, x to the right (increasing column) and y up
(decreasing row), so a top-down picture of the map reads like the text.
"""

from __future__ import annotations

import heapq
import re
from collections import deque
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from guidedog.envs.events import egocentric

WALL, FREE, START, GOAL = "#", ".", "S", "G"
_CELL_CHARS = {WALL, FREE, START, GOAL}
_MAPS_DIR = Path(__file__).parent / "maps"
_MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))

Cell = tuple[int, int]


class LayoutError(ValueError):
    """A malformed or unusable maze layout; the message names the problem and where."""


@dataclass(frozen=True)
class RouteHintConfig:
    """The "route_hint" observation: the direction to the point ``route_hint_lookahead`` metres down the geodesic
    route to the goal (see :meth:`Layout.route_hint_points`)."""

    route_hint_lookahead: float = 1.0

    def __post_init__(self):
        if not 0 <= self.route_hint_lookahead <= 10:
            raise ValueError(f"route_hint_lookahead must be in [0, 10] metres, got {self.route_hint_lookahead}")


@dataclass(frozen=True)
class PedestrianRoute:
    """A closed loop of waypoint cells walked at a speed drawn (per seed) from ``speed``."""

    waypoints: tuple[Cell, ...]
    speed: tuple[float, float]


def wall_boxes(walls: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover the wall cells with few axis-aligned boxes ``(row0, col0, rows, cols)``.

    Greedy: extend each run of wall cells along its row, then down while the rows below match, so a maze of
    hundreds of wall cells becomes a few dozen geoms (fewer collision pairs, faster ray casts).
    """
    todo = np.array(walls, dtype=bool)
    boxes = []
    n_rows, n_cols = todo.shape
    for r in range(n_rows):
        c = 0
        while c < n_cols:
            if not todo[r, c]:
                c += 1
                continue
            c1 = c
            while c1 + 1 < n_cols and todo[r, c1 + 1]:
                c1 += 1
            r1 = r
            while r1 + 1 < n_rows and todo[r1 + 1, c : c1 + 1].all():
                r1 += 1
            todo[r : r1 + 1, c : c1 + 1] = False
            boxes.append((r, c, r1 - r + 1, c1 - c + 1))
            c = c1 + 1
    return boxes


@dataclass(frozen=True, eq=False)
class Layout:
    """A validated maze: the wall grid, start, goal, pedestrian routes and grid geometry."""

    walls: np.ndarray  # bool (rows, cols), True where a wall stands
    start: Cell
    goal: Cell
    pedestrians: tuple[PedestrianRoute, ...] = ()
    name: str = "custom"
    cell_size: float = 0.5
    shape: tuple[int, int] = (20, 20)
    _distance: np.ndarray = field(init=False, repr=False, compare=False)

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_text(
        cls, text: str, *, name: str = "custom", shape: tuple[int, int] = (20, 20), cell_size: float = 0.5
    ) -> Layout:
        """Parse and validate a text map (and any ``pedestrian`` lines after it)."""
        if not isinstance(text, str):
            raise LayoutError(f"layout text must be a str, got {type(text).__name__}")
        lines = [line.rstrip() for line in text.strip("\n").splitlines()]
        grid_lines = [line for line in lines if line and not line.lower().startswith("pedestrian")]
        ped_lines = [(i, line) for i, line in enumerate(lines) if line.lower().startswith("pedestrian")]
        rows, cols = shape
        if len(grid_lines) != rows:
            raise LayoutError(f"layout {name!r}: expected {rows} map rows, got {len(grid_lines)}")
        walls = np.zeros(shape, dtype=bool)
        starts: list[Cell] = []
        goals: list[Cell] = []
        for r, line in enumerate(grid_lines):
            if len(line) != cols:
                raise LayoutError(f"layout {name!r}: row {r} has {len(line)} columns, expected {cols}")
            for c, ch in enumerate(line):
                if ch not in _CELL_CHARS:
                    raise LayoutError(
                        f"layout {name!r}: unknown character {ch!r} at row {r}, col {c} "
                        f"(use '#' wall, '.' free, 'S' start, 'G' goal)"
                    )
                walls[r, c] = ch == WALL
                if ch == START:
                    starts.append((r, c))
                elif ch == GOAL:
                    goals.append((r, c))
        for label, found in (("start 'S'", starts), ("goal 'G'", goals)):
            if not found:
                raise LayoutError(f"layout {name!r}: no {label} cell")
            if len(found) > 1:
                raise LayoutError(f"layout {name!r}: {len(found)} {label} cells at {found}; need exactly one")
        peds = tuple(_parse_pedestrian(line, lineno, name) for lineno, line in ped_lines)
        return cls(walls, starts[0], goals[0], peds, name=name, cell_size=cell_size, shape=shape)

    @classmethod
    def from_file(cls, path: str | Path, **kwargs) -> Layout:
        """Load a text map from a file (the file's stem is the layout's name unless given)."""
        path = Path(path)
        if not _is_file(path):
            raise LayoutError(f"layout file {str(path)!r} does not exist")
        kwargs.setdefault("name", path.stem)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise LayoutError(f"layout file {str(path)!r} cannot be read as UTF-8 text: {e}") from None
        return cls.from_text(text, **kwargs)

    @classmethod
    def builtin(cls, name: str) -> Layout:
        """One of the built-in layouts by name (see :func:`builtin_names`)."""
        path = _MAPS_DIR / f"{name}.txt"
        if not _is_file(path):
            raise LayoutError(f"unknown built-in layout {name!r}; choose one of {builtin_names()}")
        return cls.from_file(path, name=name)

    def __post_init__(self) -> None:
        walls = np.asarray(self.walls, dtype=bool)
        if walls.shape != tuple(self.shape):
            raise LayoutError(f"layout {self.name!r}: wall grid has shape {walls.shape}, expected {self.shape}")
        walls.setflags(write=False)
        object.__setattr__(self, "walls", walls)
        for label, cell in (("start", self.start), ("goal", self.goal)):
            self._check_cell(cell, f"{label} cell")
        for i, ped in enumerate(self.pedestrians):
            if len(ped.waypoints) < 2:
                raise LayoutError(f"layout {self.name!r}: pedestrian {i} needs at least 2 waypoints")
            for cell in ped.waypoints:
                self._check_cell(cell, f"pedestrian {i} route cell")
            lo, hi = ped.speed
            if not 0 < lo <= hi < np.inf:
                raise LayoutError(f"layout {self.name!r}: pedestrian {i} speed range {ped.speed} is not "
                                  f"0 < lo <= hi < inf")
        distance = self._bfs(self.goal)
        if not np.isfinite(distance[self.start]):
            raise LayoutError(
                f"layout {self.name!r}: goal {self.goal} is unreachable from start {self.start} "
                f"(walls enclose one of them)"
            )
        distance.setflags(write=False)
        object.__setattr__(self, "_distance", distance)

    def _check_cell(self, cell: Cell, label: str) -> None:
        r, c = cell
        if not (0 <= r < self.shape[0] and 0 <= c < self.shape[1]):
            raise LayoutError(f"layout {self.name!r}: {label} {cell} is outside the {self.shape} grid")
        if self.walls[r, c]:
            raise LayoutError(f"layout {self.name!r}: {label} {cell} is inside a wall")

    # ------------------------------------------------------------------ geometry
    @property
    def size(self) -> tuple[float, float]:
        """Arena extent (width along x, height along y) in metres."""
        return self.shape[1] * self.cell_size, self.shape[0] * self.cell_size

    def cell_to_world(self, cells) -> np.ndarray:
        """Cell centre(s) ``(row, col)`` -> world ``(x, y)`` in metres; works on (..., 2) arrays."""
        cells = np.asarray(cells, dtype=float)
        x = (cells[..., 1] + 0.5) * self.cell_size - self.size[0] / 2
        y = self.size[1] / 2 - (cells[..., 0] + 0.5) * self.cell_size
        return np.stack([x, y], axis=-1)

    def world_to_cell(self, xy) -> np.ndarray:
        """World ``(x, y)`` -> the ``(row, col)`` cell containing it (clipped to the grid); (..., 2) arrays."""
        xy = np.asarray(xy, dtype=float)
        col = np.floor((xy[..., 0] + self.size[0] / 2) / self.cell_size)
        row = np.floor((self.size[1] / 2 - xy[..., 1]) / self.cell_size)
        row = np.clip(row, 0, self.shape[0] - 1)
        col = np.clip(col, 0, self.shape[1] - 1)
        return np.stack([row, col], axis=-1).astype(np.int64)

    def centred(self, cells) -> np.ndarray:
        """World points of ``cells`` (K, 2), each pushed up to a quarter cell away from the walls around it.

        A* routes hug walls; pushed this way a route through a two-cell corridor runs on its centre line, and a
        robot spawned there has room to turn.
        """
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        padded = np.pad(self.walls, 1, constant_values=True)
        offsets = np.zeros((len(cells), 2))
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr == dc == 0:
                    continue
                wall = padded[cells[:, 0] + 1 + dr, cells[:, 1] + 1 + dc]
                weight = 1.0 if dr == 0 or dc == 0 else 0.5
                offsets -= weight * wall[:, None] * np.array([dc, -dr], dtype=float)  # x ~ col, y ~ -row
        return self.cell_to_world(cells) + np.clip(offsets, -1, 1) * self.cell_size / 2

    @property
    def start_xy(self) -> np.ndarray:
        return self.cell_to_world(self.start)

    @property
    def goal_xy(self) -> np.ndarray:
        return self.cell_to_world(self.goal)

    # ------------------------------------------------------------------ paths
    @property
    def distance_map(self) -> np.ndarray:
        """Geodesic (4-connected BFS) distance to the goal in cells; ``inf`` in walls and unreachable cells."""
        return self._distance

    def geodesic_distance(self, xy, maps: np.ndarray | None = None, rows: np.ndarray | None = None) -> np.ndarray:
        """Geodesic (wall-aware) distance to the goal in metres from world position(s) ``(..., 2)``.

        Continuous within a cell: the smallest ``BFS distance of c + straight distance to c's centre`` over the
        position's cell and its 4 neighbours ``c``. It equals the BFS distance at cell centres and falls
        smoothly as the robot walks towards the goal, so progress shaping pays every step, not once a cell.
        ``inf`` where no neighbouring cell reaches the goal.

        ``maps`` (B, rows, cols) and ``rows`` (n,): position k (``xy`` is (n, 2)) reads distance map
        ``maps[rows[k]]`` instead of this layout's, so many mazes (or goals) on this grid take one vectorised call.
        """
        xy = np.asarray(xy, dtype=float)
        cells = self.world_to_cell(xy)
        best = np.full(xy.shape[:-1], np.inf)
        for dr, dc in ((0, 0), *_MOVES):
            r, c = cells[..., 0] + dr, cells[..., 1] + dc
            inside = (r >= 0) & (r < self.shape[0]) & (c >= 0) & (c < self.shape[1])
            r, c = np.clip(r, 0, self.shape[0] - 1), np.clip(c, 0, self.shape[1] - 1)
            centre = self.cell_to_world(np.stack([r, c], axis=-1))
            cells_distance = self._distance[r, c] if maps is None else maps[rows, r, c]
            value = cells_distance * self.cell_size + np.linalg.norm(xy - centre, axis=-1)
            best = np.where(inside & (value < best), value, best)
        return best

    def distance_from(self, cell: Cell) -> np.ndarray:
        """Geodesic (4-connected BFS) distance in cells from ``cell`` to every cell; ``inf`` where unreachable."""
        return self._bfs((int(cell[0]), int(cell[1])))

    def _bfs(self, source: Cell) -> np.ndarray:
        rows, cols = self.shape
        blocked = self.walls.tolist()  # Python lists: a scalar lookup costs a fraction of numpy's
        dist = [[np.inf] * cols for _ in range(rows)]
        dist[source[0]][source[1]] = 0
        queue = deque([(source[0], source[1])])
        while queue:
            r, c = queue.popleft()
            step = dist[r][c] + 1
            for dr, dc in _MOVES:
                nr, nc = r + dr, c + dc
                if 0 <= nr < rows and 0 <= nc < cols and not blocked[nr][nc] and dist[nr][nc] == np.inf:
                    dist[nr][nc] = step
                    queue.append((nr, nc))
        return np.array(dist, dtype=float)

    def route_hint_points(self, lookahead: float = 1.0) -> np.ndarray:
        """(rows, cols, 2) world point ``lookahead`` metres (k whole cells) down the geodesic route to the goal from
        every cell: the mean centre of the cells k steps down every shortest route from it (so a corridor's cross
        section averages to its centre line and ties do not zig-zag); the goal from cells within k of it and from
        cells that do not reach it. Cached per lookahead: what a guide dog with the building's floor plan would aim
        at next."""
        cache = self.__dict__.setdefault("_route_hints", {})
        if lookahead not in cache:
            if not lookahead >= 0:
                raise ValueError(f"route hint lookahead must be >= 0 metres, got {lookahead}")
            k = int(round(lookahead / self.cell_size))
            rows, cols = self.shape
            padded = np.pad(self._distance, k, constant_values=np.inf)
            here = self._distance

            def dist(offset):
                return padded[k + offset[0]: k + offset[0] + rows, k + offset[1]: k + offset[1] + cols]

            reach = {(0, 0): np.isfinite(here)}  # offset -> cells from which that offset is j steps down a route
            for j in range(1, k + 1):
                nxt = {}
                for (r0, c0), ok in reach.items():
                    for dr, dc in _MOVES:
                        o = (r0 + dr, c0 + dc)
                        step = ok & (dist(o) == here - j)
                        nxt[o] = nxt[o] | step if o in nxt else step
                reach = nxt
            total, count = np.zeros((rows, cols, 2)), np.zeros((rows, cols))
            # cell centres along each axis, k cells beyond the grid: cell_to_world's arithmetic, computed once
            xs = (np.arange(-k, cols + k, dtype=float) + 0.5) * self.cell_size - self.size[0] / 2
            ys = self.size[1] / 2 - (np.arange(-k, rows + k, dtype=float) + 0.5) * self.cell_size
            for (dr, dc), ok in reach.items():
                total[..., 0] += ok * xs[k + dc: k + dc + cols][None, :]
                total[..., 1] += ok * ys[k + dr: k + dr + rows][:, None]
                count += ok
            points = np.where(count[..., None] > 0, total / np.maximum(count, 1)[..., None], self.goal_xy)
            points.setflags(write=False)
            cache[lookahead] = points
        return cache[lookahead]

    def route_hint(self, xy, heading, lookahead: float = 1.0, points: np.ndarray | None = None,
                   rows: np.ndarray | None = None) -> np.ndarray:
        """Unit vector (..., 2), in the robot's frame (x ahead, y left), towards the route hint point of the cell
        each position ``xy`` (..., 2) lies in; ``heading`` (...) in radians (see :meth:`route_hint_points`).
        ``points`` (B, rows, cols, 2) and ``rows`` (n,): position k reads ``points[rows[k]]``, route hint points of
        other mazes or goals on this grid, instead of this layout's (as :meth:`geodesic_distance`'s ``maps``)."""
        xy, heading = np.asarray(xy, dtype=float), np.asarray(heading, dtype=float)
        cells = self.world_to_cell(xy)
        target = self.route_hint_points(lookahead)[cells[..., 0], cells[..., 1]] if points is None else \
            points[rows, cells[..., 0], cells[..., 1]]
        local = egocentric(target - xy, heading)
        norm = np.linalg.norm(local, axis=-1, keepdims=True)
        return np.where(norm > 1e-9, local / np.maximum(norm, 1e-9), 0.0)

    def shortest_path(self, start: Cell | None = None, goal: Cell | None = None) -> list[Cell]:
        """A* (4-connected, Manhattan heuristic) from ``start`` to ``goal``: the list of cells, both ends included.

        Ties are broken towards the straightest path, so the route has no needless zig-zags. The route from the
        layout's own start to its own goal is cached (every episode on a maze asks for it).
        """
        if start is None and goal is None:
            return list(self._route)
        start = tuple(start) if start is not None else self.start
        goal = tuple(goal) if goal is not None else self.goal
        return self._a_star(start, goal)

    @cached_property
    def wall_boxes(self) -> tuple[tuple[int, int, int, int], ...]:
        """:func:`wall_boxes` of this layout's walls, once: a wall pool places them at every switch to it."""
        return tuple(wall_boxes(self.walls))

    @cached_property
    def _route(self) -> tuple[Cell, ...]:
        return tuple(self._a_star(self.start, self.goal))

    def share_route(self, other: Layout) -> None:
        """Take ``other``'s A* route if it found it and has the same walls, start and goal (so the same route)."""
        if "_route" in other.__dict__ and (other.start, other.goal) == (self.start, self.goal) and \
                np.array_equal(other.walls, self.walls):
            self.__dict__["_route"] = other._route

    def _a_star(self, start: Cell, goal: Cell) -> list[Cell]:
        self._check_cell(start, "path start")
        self._check_cell(goal, "path goal")
        rows, cols = self.shape
        free = (~self.walls).ravel().tolist()
        gr, gc = int(goal[0]), int(goal[1])
        # cells as flat indices r * cols + c (ordered as (r, c) tuples, so heap ties pop in the same order), a
        # state as (cell, incoming direction), a cost (steps, turns) as steps * 4096 + turns: straight paths win
        moves = [(nd, dr * cols + dc, dr, dc) for nd, (dr, dc) in enumerate(_MOVES)]
        source = int(start[0]) * cols + int(start[1])
        target = gr * cols + gc
        open_heap: list = [(abs(int(start[0]) - gr) + abs(int(start[1]) - gc), 0, 0, source, -1)]
        best: dict = {(source, -1): 0}
        parent: dict = {}
        while open_heap:
            _, steps, turns, cell, d = heapq.heappop(open_heap)
            if cell == target:
                path = [cell]
                key = (cell, d)
                while key in parent:
                    key = parent[key]
                    path.append(key[0])
                return [divmod(k, cols) for k in path[::-1]]
            if best.get((cell, d), 1 << 62) < steps * 4096 + turns:
                continue
            r, c = divmod(cell, cols)
            for nd, offset, dr, dc in moves:
                nr, nc = r + dr, c + dc
                nxt = cell + offset
                if not (0 <= nr < rows and 0 <= nc < cols) or not free[nxt]:
                    continue
                n_turns = turns + (d != -1 and nd != d)
                cost = (steps + 1) * 4096 + n_turns
                if cost < best.get((nxt, nd), 1 << 62):
                    best[(nxt, nd)] = cost
                    parent[(nxt, nd)] = (cell, d)
                    heapq.heappush(open_heap, (steps + 1 + abs(nr - gr) + abs(nc - gc), steps + 1, n_turns, nxt, nd))
        raise LayoutError(f"layout {self.name!r}: no path from {start} to {goal}")

    def shortest_path_length(self) -> float:
        """Length in metres of the A* route between the centres of the start and goal cells."""
        return (len(self.shortest_path()) - 1) * self.cell_size

    # ------------------------------------------------------------------ text
    def to_text(self) -> str:
        """The layout as a text map (with its pedestrian lines), parseable by :meth:`from_text`."""
        chars = np.where(self.walls, WALL, FREE).astype("<U1")
        chars[self.start] = START
        chars[self.goal] = GOAL
        lines = ["".join(row) for row in chars]
        for ped in self.pedestrians:
            lo, hi = ped.speed
            speed = f"{lo:g}" if lo == hi else f"{lo:g}-{hi:g}"
            lines.append(f"pedestrian {speed}: " + " ".join(f"{r},{c}" for r, c in ped.waypoints))
        return "\n".join(lines) + "\n"


def _parse_pedestrian(line: str, lineno: int, name: str) -> PedestrianRoute:
    where = f"layout {name!r}, line {lineno}"
    head, sep, tail = line.partition(":")
    parts = head.split()
    if not sep or len(parts) != 2:
        raise LayoutError(f"{where}: expected 'pedestrian SPEED[-SPEED]: r,c r,c ...', got {line!r}")
    try:
        lo, _, hi = parts[1].partition("-")
        speed = (float(lo), float(hi or lo))
    except ValueError:
        raise LayoutError(f"{where}: bad pedestrian speed {parts[1]!r}") from None
    cells = []
    for token in tail.split():
        try:
            r, c = (int(v) for v in token.split(","))
        except ValueError:
            raise LayoutError(f"{where}: bad waypoint {token!r}, expected 'row,col'") from None
        cells.append((r, c))
    return PedestrianRoute(tuple(cells), speed)


def _is_file(path: Path) -> bool:
    try:
        return path.is_file()
    except OSError:  # a name the OS rejects as a path (too long, ...) is no file
        return False


def builtin_names() -> list[str]:
    """Names of the built-in layouts."""
    return sorted(p.stem for p in _MAPS_DIR.glob("*.txt"))


def resolve_layout(layout: str | Path | Layout) -> Layout:
    """Accept a Layout, a built-in name, a held-out maze name (``heldout_static_007``), a path to a text map, or
    the text itself."""
    if isinstance(layout, Layout):
        return layout
    if isinstance(layout, Path):
        return Layout.from_file(layout)
    if isinstance(layout, str):
        if "\n" in layout:
            return Layout.from_text(layout)
        if layout in builtin_names():
            return Layout.builtin(layout)
        held = re.fullmatch(r"(heldout_[a-z]+)_[0-9]{3}", layout)  # a maze of a held-out set (envs/mazes.py)
        if held and _is_file(_MAPS_DIR / held[1] / f"{layout}.txt"):
            return Layout.from_file(_MAPS_DIR / held[1] / f"{layout}.txt")
        if _is_file(Path(layout)):
            return Layout.from_file(layout)
        raise LayoutError(f"unknown layout {layout!r}: not a built-in ({builtin_names()}) nor a file")
    raise LayoutError(f"layout must be a Layout, a name, a path or map text; got {type(layout).__name__}")
