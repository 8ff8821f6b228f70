"""Pedestrians: bodies on planar slide joints driven by velocity actuators, walking waypoint loops.

Slide joints with velocity actuators (not mocap bodies) make walls stop them: a mocap body would pass through.
The waypoint controller is vectorised over a batch of worlds, so the dm_control task and the batched TorchRL env
share it; it runs once per macro-action, commanding a velocity that does not overshoot the next waypoint.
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


@dataclass(frozen=True)
class CrowdConfig:
    """How pedestrians treat the robot.

    yield_distance: a pedestrian pauses while the robot is within this many metres ahead of it (inside a
    120-degree cone around its walking direction), as people do for a dog underfoot; 0 makes them walk
    through it (a 70 kg pedestrian then knocks the 1.7 kg robot over). It still blocks the way while it
    waits, and a robot that walks into one still collides.
    """

    yield_distance: float = 1.0

    def __post_init__(self):
        if not self.yield_distance >= 0:
            raise ValueError(f"yield_distance must be >= 0 metres, got {self.yield_distance}")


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
    """The layout's routes as padded arrays (world metres) for the vectorised controller."""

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

    def commands(self, positions: np.ndarray, targets: np.ndarray, speeds: np.ndarray, horizon: float,
                 robot_xy: np.ndarray | None = None, yield_distance: float = 0.0):
        """Velocity commands ``(B, P, 2)`` for the next ``horizon`` seconds, and the updated next-waypoint index.

        A pedestrian close to its waypoint aims at the next one; the commanded speed never overshoots the
        waypoint within the horizon; one blocked by a wall keeps pushing and stays put; with ``robot_xy``
        (B, 2) and ``yield_distance`` > 0, one whose way ahead the robot stands in waits.
        """
        if self.count == 0:
            return np.zeros(positions.shape), targets
        p_idx = np.arange(self.count)[None, :]
        goal = self.waypoints[p_idx, targets]
        reach = speeds * horizon
        # switch to the next waypoint once within half a macro's reach (actuator lag makes exact arrival slow)
        arrived = np.linalg.norm(goal - positions, axis=-1) < 0.5 * reach + 0.05
        targets = np.where(arrived, (targets + 1) % self.num_waypoints[None, :], targets)
        goal = self.waypoints[p_idx, targets]
        delta = goal - positions
        dist = np.linalg.norm(delta, axis=-1, keepdims=True)
        step_speed = np.minimum(speeds[..., None], dist / horizon)
        heading = delta / np.maximum(dist, 1e-9)
        velocity = np.where(dist > 1e-9, heading * step_speed, 0.0)
        if robot_xy is not None and yield_distance > 0:
            to_robot = np.asarray(robot_xy, dtype=float)[:, None, :] - positions
            gap = np.linalg.norm(to_robot, axis=-1)
            ahead = (to_robot * heading).sum(axis=-1) > 0.5 * gap  # within 60 degrees of the walking direction
            velocity = np.where(((gap < yield_distance) & ahead)[..., None], 0.0, velocity)
        return velocity, targets
