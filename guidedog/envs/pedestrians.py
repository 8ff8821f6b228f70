"""Pedestrians: bodies on planar slide joints driven by velocity actuators, walking waypoint loops.

Slide joints with velocity actuators (not mocap bodies) make walls stop them: a mocap body would pass through.
The waypoint controller is vectorised over a batch of worlds, so the dm_control task and the batched TorchRL env
share it; it runs once per macro-action, commanding a velocity that does not overshoot the next waypoint.

How a pedestrian gives way to the robot (and to any other agent it is handed, e.g. a handler later) is the
crowd option ``pedestrian_avoidance``: ``"stop"`` (the default, the thesis's ``dynamic`` world) waits while the
robot stands within ``yield_distance`` ahead; ``"sidestep"`` slows down and shifts towards the free side of the
corridor (the side away from the robot, as far as the walls allow), passes, and heads back to its loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from dm_control import composer, mjcf

from guidedog.envs.arena import OBSTACLE_GROUP
from guidedog.envs.layout import Layout

PEDESTRIAN_RADIUS = 0.2
PEDESTRIAN_HEIGHT = 1.7
PEDESTRIAN_MASS = 70.0
AVOIDANCE_MODES = ("stop", "sidestep")
# The robot's footprint as a circle: measured over the gait, its geoms reach 0.16 m to either side of the torso
# and 0.20 m along its diagonal.
AGENT_RADIUS = 0.22

# "sidestep": how a pedestrian gives way.
WALL_MARGIN = 0.05  # a sidestep target keeps the body this far off the walls (actuator lag can overshoot ~4 cm)
PASS_MARGIN = 0.15  # lateral room between bodies a pedestrian aims for when it passes an agent
CONTACT_MARGIN = 0.02  # less lateral room than this between bodies and the two would touch: it waits instead
STOP_GAP = 0.25  # body-to-body gap at which a pedestrian that cannot pass waits
SLOW_FACTOR = 0.5  # walking speed, as a fraction of its own, while it gives way
MAX_LATERAL_SPEED = 0.6  # m/s sideways (the 50 ms actuator lag carries it ~3 cm past a target)
SIDESTEP_RANGE = 0.75  # the farthest lateral shift considered (m) ...
SIDESTEP_STEP = 0.05  # ... sampled at this spacing, ...
SIDESTEP_REFINE = 4  # ... the farthest feasible one to a quarter of it
SHIFT_COST = 0.1  # weight of the offset from the route against the lack of room (small shifts in the open)
LINE_TOLERANCE = 0.25  # farther than this off its route's line (more than it cuts a corner) it walks back sideways
KEEP_RIGHT = 1e-4  # ties (an agent dead ahead, both sides equally free) go to the pedestrian's right


@dataclass(frozen=True)
class CrowdConfig:
    """How pedestrians treat the robot (world options of the same names).

    pedestrian_avoidance: ``"stop"`` (default) or ``"sidestep"``.

    - ``"stop"``: a pedestrian pauses while the robot is within ``yield_distance`` metres ahead of it (inside a
      120-degree cone around its walking direction), as people do for a dog underfoot; ``yield_distance=0``
      makes them walk through it (a 70 kg pedestrian then knocks the 1.7 kg robot over). It still blocks the
      way while it waits, and a robot that walks into one still collides.
    - ``"sidestep"``: once the robot is within ``avoidance_distance`` metres, in sight (no wall between them)
      and not yet passed, a pedestrian slows to half its speed and shifts sideways towards the free side: the
      offset across its route that leaves the most room to the robot (a circle of ``AGENT_RADIUS``; it aims
      for 0.15 m between bodies) and strays least from its route, among the offsets it can walk to sideways
      without coming within its radius + 5 cm of a wall (sampled against the wall grid every 5 cm up to
      0.75 m, the farthest refined to 1.25 cm) or into the robot; ties go to its right. It moves there at up
      to 0.6 m/s; if the robot still stands in its way there, it waits 0.25 m short of it. Once past, it walks
      back sideways to its route (when more than 0.25 m off it) and on. With nobody in range, on its route,
      it walks exactly as in ``"stop"``. In a 1 m corridor it leaves 0.55 m free beside it.
      ``avoidance_distance=0`` walks through the robot; ``yield_distance`` is not used.
    """

    yield_distance: float = 1.0
    pedestrian_avoidance: str = "stop"
    avoidance_distance: float = 2.0

    def __post_init__(self):
        if not self.yield_distance >= 0:
            raise ValueError(f"yield_distance must be >= 0 metres, got {self.yield_distance}")
        if self.pedestrian_avoidance not in AVOIDANCE_MODES:
            raise ValueError(f"pedestrian_avoidance must be one of {AVOIDANCE_MODES}, "
                             f"got {self.pedestrian_avoidance!r}")
        if not self.avoidance_distance >= 0:
            raise ValueError(f"avoidance_distance must be >= 0 metres, got {self.avoidance_distance}")


class Pedestrian(composer.Entity):
    """A person as a cylinder that slides in x and y; ``ctrl`` is its commanded velocity (m/s)."""

    def _build(self, name: str = "pedestrian", radius: float = PEDESTRIAN_RADIUS,
               height: float = PEDESTRIAN_HEIGHT, mass: float = PEDESTRIAN_MASS, max_force: float = 400.0):
        self._mjcf_root = mjcf.RootElement(model=name)
        self._body = self._mjcf_root.worldbody.add("body", name="body")
        self._joints = [
            self._body.add("joint", name=f"slide_{axis}", type="slide", axis=vec, damping=0.0)
            for axis, vec in (("x", (1, 0, 0)), ("y", (0, 1, 0)))
        ]
        # Bottom 2 cm above the floor: no floor contact, so nothing but walls, robots and people slows it.
        self._geom = self._body.add(
            "geom", name="body", type="cylinder", size=(radius, height / 2 - 0.01), pos=(0, 0, height / 2 + 0.01),
            mass=mass, rgba=(0.85, 0.45, 0.2, 1), group=OBSTACLE_GROUP, friction=(0.3, 0.005, 0.0001),
        )
        kv = mass / 0.05  # 50 ms velocity time constant
        self._actuators = [
            self._mjcf_root.actuator.add(
                "velocity", name=f"v{j.name[-1]}", joint=j, kv=kv, ctrlrange=(-3, 3),
                forcerange=(-max_force, max_force), forcelimited=True, ctrllimited=True,
            )
            for j in self._joints
        ]

    @property
    def mjcf_model(self):
        return self._mjcf_root

    @property
    def root_body(self):
        return self._body

    @property
    def joints(self):
        return self._joints

    @property
    def actuators(self):
        return self._actuators

    @property
    def geom(self):
        return self._geom


class PedestrianRoutes:
    """The layout's routes as padded arrays (world metres) for the vectorised controller, and its wall grid."""

    def __init__(self, layout: Layout):
        self.count = len(layout.pedestrians)
        width = max((len(p.waypoints) for p in layout.pedestrians), default=1)
        self.waypoints = np.zeros((self.count, width, 2))
        self.num_waypoints = np.ones(self.count, dtype=np.int64)
        self.speed_range = np.zeros((self.count, 2))
        for i, ped in enumerate(layout.pedestrians):
            pts = layout.cell_to_world(np.array(ped.waypoints))
            self.waypoints[i, : len(pts)] = pts
            self.num_waypoints[i] = len(pts)
            self.speed_range[i] = ped.speed
        self.walls = layout.walls
        self.cell_size = layout.cell_size
        self.extent = np.array(layout.size)  # metres along x and y; the arena's centre is the origin

    def sample(self, rng: np.random.Generator | np.random.RandomState, batch: int = 1):
        """Seeded speeds and phases: returns ``positions (B, P, 2), next_waypoint (B, P), speeds (B, P)``."""
        lo, hi = self.speed_range[:, 0], self.speed_range[:, 1]
        speeds = lo + (hi - lo) * rng.uniform(size=(batch, self.count))
        phases = rng.uniform(size=(batch, self.count))
        positions = np.zeros((batch, self.count, 2))
        targets = np.zeros((batch, self.count), dtype=np.int64)
        for p in range(self.count):
            n = self.num_waypoints[p]
            pts = self.waypoints[p, :n]
            seg = np.roll(pts, -1, axis=0) - pts
            lengths = np.linalg.norm(seg, axis=1)
            cum = np.concatenate([[0.0], np.cumsum(lengths)])
            s = phases[:, p] * cum[-1]
            k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, n - 1)
            frac = ((s - cum[k]) / np.maximum(lengths[k], 1e-9))[:, None]
            positions[:, p] = pts[k] + frac * seg[k]
            targets[:, p] = (k + 1) % n
        return positions, targets, speeds

    def _waypoint(self, targets: np.ndarray) -> np.ndarray:
        """The waypoints (B, P, 2) that ``targets`` (B, P) index, in each pedestrian's loop."""
        return self.waypoints[np.arange(self.count)[None, :], targets]

    def _loop_lengths(self) -> np.ndarray:
        """Waypoints per loop, broadcastable against (B, P)."""
        return self.num_waypoints[None, :]

    def commands(self, positions: np.ndarray, targets: np.ndarray, speeds: np.ndarray, horizon: float,
                 robot_xy: np.ndarray | None = None, yield_distance: float | None = None, *,
                 crowd: CrowdConfig | None = None, agents: np.ndarray | None = None,
                 agent_radius: float | np.ndarray = AGENT_RADIUS, walls: np.ndarray | None = None):
        """Velocity commands ``(B, P, 2)`` for the next ``horizon`` seconds, and the updated next-waypoint index.

        A pedestrian close to its waypoint aims at the next one; the commanded speed never overshoots the
        waypoint within the horizon; one blocked by a wall keeps pushing and stays put. Whom it gives way to:
        ``robot_xy`` (B, 2) and ``agents`` (B, A, 2) (any others, e.g. a handler; the robot counts first), each
        a circle of ``agent_radius`` (a scalar, (A',) or (B, A') for the A' = 1 + A or A agents). How:
        ``crowd`` (a :class:`CrowdConfig`: ``"stop"`` within its ``yield_distance``, or ``"sidestep"``), or
        without one, ``"stop"`` within ``yield_distance`` (default 0: never). ``walls``: the wall grid, (R, C)
        or one per world (B, R, C), of the same shape and cell size as the layout's (default: the layout's).
        """
        if crowd is not None and yield_distance is not None:
            raise ValueError("give the crowd config or a yield_distance, not both")
        if crowd is None:
            crowd = CrowdConfig(yield_distance=0.0 if yield_distance is None else yield_distance)
        if self.count == 0:
            return np.zeros(positions.shape), targets
        goal = self._waypoint(targets)
        reach = speeds * horizon
        # switch to the next waypoint once within half a macro's reach (actuator lag makes exact arrival slow)
        arrived = np.linalg.norm(goal - positions, axis=-1) < 0.5 * reach + 0.05
        targets = np.where(arrived, (targets + 1) % self._loop_lengths(), targets)
        goal = self._waypoint(targets)
        delta = goal - positions
        dist = np.linalg.norm(delta, axis=-1, keepdims=True)
        step_speed = np.minimum(speeds[..., None], dist / horizon)
        heading = delta / np.maximum(dist, 1e-9)
        velocity = np.where(dist > 1e-9, heading * step_speed, 0.0)
        others = [np.asarray(a, dtype=float) for a in (robot_xy, agents) if a is not None]
        if robot_xy is not None:
            others[0] = others[0][:, None, :]
        if not others:
            return velocity, targets
        others = np.concatenate(others, axis=1) if len(others) > 1 else others[0]  # (B, A, 2)
        if crowd.pedestrian_avoidance == "stop":
            if crowd.yield_distance > 0:
                to_agent = others[:, None, :, :] - positions[:, :, None, :]
                gap = np.linalg.norm(to_agent, axis=-1)
                # within 60 degrees of the walking direction
                ahead = (to_agent * heading[:, :, None, :]).sum(axis=-1) > 0.5 * gap
                waits = ((gap < crowd.yield_distance) & ahead).any(axis=-1)
                velocity = np.where(waits[..., None], 0.0, velocity)
        elif crowd.avoidance_distance > 0:
            velocity = self._sidestep(positions, targets, speeds, velocity, horizon, others, agent_radius,
                                      crowd.avoidance_distance, walls)
        return velocity, targets

    # ------------------------------------------------------------------ sidestep
    def _sidestep(self, positions, targets, speeds, velocity, horizon, agents, agent_radius, distance, walls):
        """Velocities of the pedestrians that give way to an agent in range or walk back to their loop.

        In the frame of a pedestrian's current route segment (along it, and to its left): first where to stand
        across the corridor (the lateral shift that leaves the most room to the agents in range and the least
        offset from the route, among the shifts it can walk to sideways without coming within its radius + a
        margin of a wall or through an agent beside it), then this macro's step: sideways towards that shift at
        most ``MAX_LATERAL_SPEED``, forward at its speed (half while giving way, none past the segment's end,
        stopping ``STOP_GAP`` short of an agent still in its way) or less where the straight walk nears a wall.
        """
        n_batch, n_agents = agents.shape[0], agents.shape[1]
        radius = np.broadcast_to(np.asarray(agent_radius, dtype=float), (n_batch, n_agents))
        walls = self.walls if walls is None else np.asarray(walls, dtype=bool)
        end = self._waypoint(targets)
        seg = end - self._waypoint((targets - 1) % self._loop_lengths())
        length = np.linalg.norm(seg, axis=-1)
        along = seg / np.maximum(length, 1e-9)[..., None]
        left = np.stack([-along[..., 1], along[..., 0]], axis=-1)
        offset = ((positions - end) * left).sum(axis=-1)  # from the segment's line, to its left
        remaining = ((end - positions) * along).sum(axis=-1)  # along the segment to its end waypoint
        rel = agents[:, None, :, :] - positions[:, :, None, :]  # (B, P, A, 2)
        lon = (rel * along[:, :, None, :]).sum(axis=-1)  # ahead
        lat = (rel * left[:, :, None, :]).sum(axis=-1)  # to the left
        reach = np.broadcast_to(PEDESTRIAN_RADIUS + radius[:, None, :], lon.shape)  # centre distance at contact
        segment = length > 1e-9
        near = (np.linalg.norm(rel, axis=-1) < distance) & (lon > -reach - STOP_GAP) & segment[..., None]
        if near.any():  # in range and not yet passed (by a gap): also in sight, no wall between
            b, p, a = np.nonzero(near)
            seen = self._in_sight(positions[b, p], agents[b, a], walls, b)
            near[b[~seen], p[~seen], a[~seen]] = False
        b, p = np.nonzero((near.any(axis=-1) | (np.abs(offset) > LINE_TOLERANCE)) & segment)
        if b.size == 0:
            return velocity
        w, lat, lon, reach = near[b, p], lat[b, p], lon[b, p], reach[b, p]  # (M, A)
        along, left, pos, offset = along[b, p], left[b, p], positions[b, p], offset[b, p]
        rows = np.arange(b.size)

        # 1. where to stand: shifts s sideways; one is feasible if every shift between 0 and s keeps clear of the
        # walls by the radius + margin (or, squeezed already, gets no closer); sampled coarsely, then the
        # farthest feasible shift on each side refined ...
        coarse = np.arange(-SIDESTEP_RANGE, SIDESTEP_RANGE + SIDESTEP_STEP / 2, SIDESTEP_STEP)
        zero = int(np.argmin(np.abs(coarse)))
        coarse[zero] = 0.0
        clearance = self._clearance_across(pos, left, coarse, walls, b)
        needed = np.minimum(PEDESTRIAN_RADIUS + WALL_MARGIN, clearance[:, zero])
        ok = clearance >= needed[:, None]
        ok[:, zero:] = np.logical_and.accumulate(ok[:, zero:], axis=1)
        ok[:, : zero + 1] = np.logical_and.accumulate(ok[:, zero::-1], axis=1)[:, ::-1]
        ends = []
        fine = np.arange(1, SIDESTEP_REFINE) / SIDESTEP_REFINE * SIDESTEP_STEP  # between two coarse samples
        for sign, side_ok in ((1.0, ok[:, zero:]), (-1.0, ok[:, zero::-1])):
            last = side_ok.sum(axis=1) - 1  # the farthest feasible coarse sample on this side
            far = coarse[zero + int(sign) * last]
            tries = far[:, None] + sign * fine[None, :]  # (M, R - 1)
            inner = self._clearance_across(pos, left, tries, walls, b) >= needed[:, None]
            inner = np.logical_and.accumulate(inner, axis=1) & (last < side_ok.shape[1] - 1)[:, None]
            ends.append(np.where(inner.any(axis=1), tries[rows, inner.sum(axis=1) - 1], far))
        shifts = np.concatenate([np.broadcast_to(coarse, ok.shape), np.stack(ends, axis=1)], axis=1)  # (M, K + 2)
        ok = np.concatenate([ok, np.ones((b.size, 2), dtype=bool)], axis=1)
        # ... and the sideways walk does not run into an agent (it comes within touching distance, closing in)
        lo, hi = np.minimum(shifts, 0.0)[..., None], np.maximum(shifts, 0.0)[..., None]
        crossed = (lat[:, None, :] >= lo) & (lat[:, None, :] <= hi)
        room = np.abs(lat[:, None, :] - shifts[..., None])  # (M, K + 2, A) centre distance across
        closest = np.where(crossed, 0.0, np.minimum(np.abs(lat)[:, None, :], room))
        touches = np.hypot(lon[:, None, :], closest) < reach[:, None, :] + CONTACT_MARGIN
        through = w[:, None, :] & touches & (closest < np.abs(lat)[:, None, :] - 1e-9)
        ok &= ~through.any(axis=-1)
        short = np.maximum(reach[:, None, :] + PASS_MARGIN - room, 0.0) * w[:, None, :]
        cost = (short ** 2).sum(axis=-1) + SHIFT_COST * (offset[:, None] + shifts) ** 2 + KEEP_RIGHT * shifts
        best = np.where(ok, cost, np.inf).argmin(axis=1)
        shift = shifts[rows, best]

        # 2. this macro's step
        side = np.clip(shift, -MAX_LATERAL_SPEED * horizon, MAX_LATERAL_SPEED * horizon)
        giving_way = (short[rows, best] > 0).any(axis=-1) | (w.any(axis=-1) & (np.abs(shift) > 0.01))
        forward = np.minimum(speeds[b, p] * horizon, np.maximum(remaining[b, p], 0.0))
        forward = forward * np.where(giving_way, SLOW_FACTOR, 1.0)
        across = np.minimum(np.abs(lat), np.abs(lat - side[:, None]))
        blocking = w & (lon > 0) & (across < reach + CONTACT_MARGIN)
        forward = np.minimum(forward, np.maximum(np.where(blocking, lon - reach - STOP_GAP, np.inf).min(axis=-1), 0))
        # the longest of a full, a half and no step forward whose straight walk keeps clear of the walls
        fractions = np.array([1.0, 0.5, 0.0])
        t = np.linspace(1 / 6, 1.0, 6)
        walk = (side[:, None, None] * left[:, None, :]
                + (fractions[None, :, None] * forward[:, None, None]) * along[:, None, :])
        points = pos[:, None, None, :] + t[None, None, :, None] * walk[:, :, None, :]  # (M, 3, 6, 2)
        path = self.wall_clearance(points, walls, np.broadcast_to(b[:, None, None], points.shape[:-1])).min(axis=-1)
        clear = path >= needed[:, None]
        clear[:, -1] = True  # sideways only: within the shifts found feasible above
        velocity = velocity.copy()
        velocity[b, p] = walk[rows, clear.argmax(axis=1)] / horizon
        return velocity

    def _clearance_across(self, pos, left, shifts, walls, world):
        """Wall clearance (M, K) of the points ``shifts`` (K,) or (M, K) to the left of ``pos`` (M, 2)."""
        shifts = np.broadcast_to(shifts, (pos.shape[0], np.shape(shifts)[-1]))
        points = pos[:, None, :] + shifts[..., None] * left[:, None, :]
        return self.wall_clearance(points, walls, np.broadcast_to(world[:, None], shifts.shape))

    def _cells(self, xy: np.ndarray) -> np.ndarray:
        """Continuous (row, col) grid coordinates of world points (..., 2): cell (r, c) spans [r, r+1) x [c, c+1)."""
        col = (xy[..., 0] + self.extent[0] / 2) / self.cell_size
        row = (self.extent[1] / 2 - xy[..., 1]) / self.cell_size
        return np.stack([row, col], axis=-1)

    def _is_wall(self, walls: np.ndarray, world: np.ndarray, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """Wall lookup of integer cells (outside the grid counts as wall) in the grid of each point's world."""
        rows, cols = walls.shape[-2:]
        inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
        r, c = np.clip(row, 0, rows - 1), np.clip(col, 0, cols - 1)
        hit = walls[r, c] if walls.ndim == 2 else walls[world, r, c]
        return hit | ~inside

    def wall_clearance(self, xy: np.ndarray, walls: np.ndarray | None = None,
                       world: np.ndarray | None = None) -> np.ndarray:
        """Distance (m) from world points (..., 2) to the nearest wall cell (outside the grid counts as wall);
        exact below one cell size, which it returns for anything farther.

        ``walls``: (R, C), or (B, R, C) with ``world`` (...) naming each point's grid; default the layout's.
        """
        walls = self.walls if walls is None else np.asarray(walls, dtype=bool)
        rows, cols = walls.shape[-2:]
        padded = np.pad(walls, [(0, 0)] * (walls.ndim - 2) + [(1, 1), (1, 1)], constant_values=True)
        rc = self._cells(np.asarray(xy, dtype=float))
        base = np.floor(rc)
        frac = rc - base  # where in its cell the point lies
        base = base.astype(np.int64)
        inside = (base >= 0).all(axis=-1) & (base < [rows, cols]).all(axis=-1)
        base = np.clip(base, 0, [rows - 1, cols - 1])
        # a wall outside the 3 x 3 block around a point is at least one cell away; the gap to a neighbour above
        # (left) is the fraction, to one below (right) one minus it, to its own row (column) none
        zero = np.zeros_like(frac[..., 0])
        gap_r = np.stack([frac[..., 0], zero, 1 - frac[..., 0]], axis=-1)[..., :, None]
        gap_c = np.stack([frac[..., 1], zero, 1 - frac[..., 1]], axis=-1)[..., None, :]
        offsets = np.arange(3)  # index into the padded grid: cell - 1 + offset + 1
        r = base[..., 0, None, None] + offsets[:, None]
        c = base[..., 1, None, None] + offsets[None, :]
        if walls.ndim == 2:
            patch = padded[r, c]
        else:
            world = np.zeros(xy.shape[:-1], dtype=np.int64) if world is None else np.asarray(world)
            patch = padded[world[..., None, None], r, c]
        dist = np.where(patch, np.hypot(gap_r, gap_c), np.inf).min(axis=(-2, -1)) * self.cell_size
        return np.where(inside, np.minimum(dist, self.cell_size), 0.0)

    def _in_sight(self, a: np.ndarray, b: np.ndarray, walls: np.ndarray, world: np.ndarray) -> np.ndarray:
        """Whether no wall cell lies on the segments between points ``a`` and ``b`` (M, 2) (sampled finely)."""
        t = np.linspace(0.0, 1.0, 12)[1:-1]
        rc = np.floor(self._cells(a[:, None, :] + t[None, :, None] * (b - a)[:, None, :])).astype(np.int64)
        hit = self._is_wall(walls, np.broadcast_to(world[:, None], rc.shape[:-1]), rc[..., 0], rc[..., 1])
        return ~hit.any(axis=-1)


def parking_spots(layout: Layout, slots: int) -> np.ndarray:
    """Where a pedestrian pool's unused bodies wait (``slots``, 2): in a row 1 m outside the grid's top-right
    corner, 1 m apart, out of every ray's and body's way."""
    width, height = layout.size
    return np.stack([width / 2 + 1.0 + np.arange(slots, dtype=float), np.full(slots, height / 2 + 1.0)], axis=-1)


class BatchedRoutes(PedestrianRoutes):
    """Per-world routes for worlds that run different layouts (one wall grid each) with a pool of ``slots``
    pedestrian bodies: world b's first ``counts[b]`` slots walk its own layout's loops, the others are parked
    (at :func:`parking_spots`, one waypoint, no speed, commanded still).

    The same controller as :class:`PedestrianRoutes` on padded per-world arrays, vectorised over worlds and
    slots: ``waypoints`` (B, K, W, 2), ``num_waypoints`` (B, K), ``speed_range`` (B, K, 2), ``active`` (B, K)
    and ``walls`` (B, R, C). :meth:`set_world` switches one world's layout; :meth:`sample_world` draws its
    speeds and phases exactly as its layout's own :class:`PedestrianRoutes` would (the same random draws).
    """

    def __init__(self, layout: Layout, num_worlds: int, slots: int):
        n, k = int(num_worlds), int(slots)
        self.count, self.num_worlds, self.shape = k, n, tuple(layout.shape)
        self.cell_size = layout.cell_size
        self.extent = np.array(layout.size)
        self.parking = parking_spots(layout, k)
        self.waypoints = np.zeros((n, k, 1, 2))
        self.num_waypoints = np.ones((n, k), dtype=np.int64)
        self.speed_range = np.zeros((n, k, 2))
        self.active = np.zeros((n, k), dtype=bool)
        self.counts = np.zeros(n, dtype=np.int64)
        self.walls = np.zeros((n, *self.shape), dtype=bool)
        self.routes: list[PedestrianRoutes | None] = [None] * n
        for b in range(n):
            self.set_world(b, layout)

    def set_world(self, b: int, layout: Layout, routes: PedestrianRoutes | None = None) -> None:
        """World ``b`` runs ``layout`` (``routes``: its :class:`PedestrianRoutes`, if already built)."""
        if tuple(layout.shape) != self.shape or layout.cell_size != self.cell_size:
            raise ValueError(f"layout {layout.name!r} is {layout.shape} of {layout.cell_size} m cells, these "
                             f"routes' grid {self.shape} of {self.cell_size} m")
        routes = routes or PedestrianRoutes(layout)
        p = routes.count
        if p > self.count:
            raise ValueError(f"layout {layout.name!r} has {p} pedestrians, more than the {self.count} pedestrian "
                             "bodies of this world (max_pedestrians)")
        width = routes.waypoints.shape[1]
        if width > self.waypoints.shape[2]:  # a longer loop than any so far: widen the padding
            self.waypoints = np.pad(self.waypoints, [(0, 0), (0, 0), (0, width - self.waypoints.shape[2]), (0, 0)],
                                    mode="edge")
        self.waypoints[b] = self.parking[:, None, :]
        self.waypoints[b, :p, :width] = routes.waypoints
        self.num_waypoints[b] = 1
        self.num_waypoints[b, :p] = routes.num_waypoints
        self.speed_range[b] = 0.0
        self.speed_range[b, :p] = routes.speed_range
        self.active[b] = np.arange(self.count) < p
        self.counts[b] = p
        self.walls[b] = layout.walls
        self.routes[b] = routes

    def sample(self, rng, batch: int = 1):
        raise TypeError("per-world routes draw one world at a time: use sample_world(b, rng)")

    def sample_world(self, b: int, rng: np.random.Generator | np.random.RandomState):
        """World ``b``'s seeded speeds and phases (the draws of its layout's own routes): positions (K, 2), the
        parked ones at their spots, next waypoints (K,) and speeds (K,) (0 for the parked)."""
        positions, targets, speeds = self.routes[b].sample(rng)
        return self._padded(b, positions[0], targets[0], speeds[0])

    def placed(self, b: int):
        """World ``b``'s pedestrians at the first waypoint of their loops at their slowest speed, without a random
        draw (where :meth:`set_world` leaves them until a reset draws their phases): as :meth:`sample_world`."""
        r = self.routes[b]
        return self._padded(b, r.waypoints[:, 0], 1 % r.num_waypoints, r.speed_range[:, 0].copy())

    def _padded(self, b, positions, targets, speeds):
        p = self.counts[b]
        out = self.parking.copy(), np.zeros(self.count, dtype=np.int64), np.zeros(self.count)
        out[0][:p], out[1][:p], out[2][:p] = positions, targets, speeds
        return out

    def _waypoint(self, targets: np.ndarray) -> np.ndarray:
        return self.waypoints[np.arange(self.num_worlds)[:, None], np.arange(self.count)[None, :], targets]

    def _loop_lengths(self) -> np.ndarray:
        return self.num_waypoints

    def commands(self, positions: np.ndarray, targets: np.ndarray, speeds: np.ndarray, horizon: float,
                 *args, **kwargs):
        """As :meth:`PedestrianRoutes.commands` for all ``num_worlds`` worlds at once (``walls`` defaults to
        each world's own grid); parked slots are commanded still."""
        if np.shape(positions)[:2] != (self.num_worlds, self.count):
            raise ValueError(f"expected positions of shape ({self.num_worlds}, {self.count}, 2), got "
                             f"{np.shape(positions)}")
        velocity, targets = super().commands(positions, targets, speeds, horizon, *args, **kwargs)
        return np.where(self.active[..., None], velocity, 0.0), targets
