"""Per-macro-step events and observation maths, vectorised over a batch of robots.

Pure numpy on arrays with a leading batch dimension, so the dm_control task (batch of 1) and the batched TorchRL
env compute exactly the same events from the same physics quantities.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

EVENT_KEYS = ("collision", "fell", "reached_goal", "timed_out", "diverged")  # the bool events of every macro-step


@dataclass(frozen=True)
class EventConfig:
    """Thresholds of the per-macro events.

    goal_radius: metres from the goal cell centre that count as arrival (a cell is 0.5 m wide).
    fall_upright: the torso's up-vector z below this is a fall (0.5 = tilted more than 60 degrees).
    time_limit: macro-actions per episode before the episode is timed out (a truncation, not a termination).
    """

    goal_radius: float = 0.3
    fall_upright: float = 0.5
    time_limit: int = 600

    def __post_init__(self):
        if not self.goal_radius > 0:
            raise ValueError(f"goal_radius must be > 0, got {self.goal_radius}")
        if not -1.0 <= self.fall_upright < 1.0:
            raise ValueError(f"fall_upright must be in [-1, 1), got {self.fall_upright}")
        if not (isinstance(self.time_limit, int | np.integer) and self.time_limit > 0):
            raise ValueError(f"time_limit must be a positive int of macro-steps, got {self.time_limit!r}")


def heading_from_quat(quat: np.ndarray) -> np.ndarray:
    """Yaw (radians, counter-clockwise from +x) of ``(..., 4)`` wxyz quaternions."""
    w, x, y, z = np.moveaxis(np.asarray(quat, dtype=float), -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def upright_from_quat(quat: np.ndarray) -> np.ndarray:
    """World-z component of the body's z axis (1 upright, 0 on its side, -1 upside down)."""
    _, x, y, _ = np.moveaxis(np.asarray(quat, dtype=float), -1, 0)
    return 1 - 2 * (x * x + y * y)


def egocentric(vectors_xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Rotate world-frame ``(B, ..., 2)`` vectors into each robot's frame (x forward, y left)."""
    c, s = np.cos(heading), np.sin(heading)
    while c.ndim < vectors_xy.ndim - 1:
        c, s = c[..., None], s[..., None]
    vx, vy = vectors_xy[..., 0], vectors_xy[..., 1]
    return np.stack([c * vx + s * vy, -s * vx + c * vy], axis=-1)


def rotate(vectors_xy: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate ``(B, ..., 2)`` vectors counter-clockwise by each row's ``angle`` (radians): a robot-frame vector
    into the world frame by its heading, the inverse of :func:`egocentric`."""
    return egocentric(vectors_xy, -np.asarray(angle, dtype=float))


def lidar_directions(num_beams: int, heading: np.ndarray) -> np.ndarray:
    """Unit ray directions ``(B, num_beams, 3)`` of a horizontal 360-degree fan; beam 0 points forward,
    beams go counter-clockwise."""
    angles = np.asarray(heading, dtype=float)[:, None] + np.arange(num_beams) * (2 * np.pi / num_beams)
    return np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=-1)


def clip_ranges(raw: np.ndarray, max_range: float) -> np.ndarray:
    """MuJoCo returns -1 for a ray that hits nothing: report the range cap instead."""
    raw = np.asarray(raw, dtype=float)
    return np.where((raw < 0) | (raw > max_range), max_range, raw)


def touched_by_sensor(counts: np.ndarray) -> np.ndarray:
    """(B, S): which of S robot-vs-obstacle contact sensors found a contact during the macro; ``counts`` (B, T, S)
    are their contact counts at each of T physics steps."""
    return np.any(np.asarray(counts) > 0.5, axis=-2)


def obstacle_contact(counts: np.ndarray) -> np.ndarray:
    """Whether the robot touched an obstacle during the macro (any sensor of :func:`touched_by_sensor`)."""
    return np.any(touched_by_sensor(counts), axis=-1)


def detect_events(
    xy: np.ndarray,
    upright: np.ndarray,
    collided: np.ndarray,
    steps: np.ndarray,
    goal_xy: np.ndarray,
    cfg: EventConfig,
    diverged: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """The events of one macro-step for a batch of robots.

    ``steps`` counts macro-steps taken in the episode including this one. ``diverged``: the physics broke down
    (the caller's check of the simulation state; a non-finite position or tilt counts too): the episode ends as
    diverged, neither a fall nor an arrival. A fall beats arrival; ``timed_out`` only applies when nothing
    terminated the episode.
    """
    xy = np.asarray(xy, dtype=float)
    upright = np.asarray(upright, dtype=float)
    broken = ~np.isfinite(upright) | ~np.all(np.isfinite(xy), axis=-1)
    diverged = broken if diverged is None else broken | np.asarray(diverged, dtype=bool)
    fell = (upright < cfg.fall_upright) & ~diverged
    dist = np.linalg.norm(xy - np.asarray(goal_xy), axis=-1)
    reached = (dist < cfg.goal_radius) & ~fell & ~diverged
    terminated = fell | reached | diverged
    timed_out = (np.asarray(steps) >= cfg.time_limit) & ~terminated
    return {
        "collision": np.asarray(collided, dtype=bool) & ~diverged,
        "fell": fell,
        "reached_goal": reached,
        "timed_out": timed_out,
        "diverged": diverged,
        "terminated": terminated,
        "truncated": timed_out,
        "goal_distance": np.where(np.isfinite(dist), dist, np.inf),
    }


@dataclass(frozen=True)
class ThesisReward:
    """The thesis's reward, the one implementation of it: the dm_control task's and the batched env's reward, and
    what :class:`~guidedog.envs.transforms.GuideDogReward` computes from TensorDict keys.

    ``reward = step + collision * [collision] + fall * [fell] + goal * [reached_goal]``, where the step penalty
    goes linearly from ``step_far`` at geodesic (wall-aware) distance ``>= start_geodesic`` to ``step_near`` at
    the goal; a non-finite distance counts as far. Float64 maths on numpy arrays.

    As world options (``load(...)``, ``make_env(...)``) the fields are spelled ``thesis_collision``,
    ``thesis_fall``, ``thesis_goal``, ``thesis_step_far`` and ``thesis_step_near`` (:data:`WORLD_OPTION_PREFIX`),
    so they never share a name with the progress reward's config keys (``collision_reward``, ...).
    """

    collision: float = -100.0
    fall: float = -50.0
    goal: float = 100.0
    step_far: float = -10.0
    step_near: float = -1.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, numbers.Real) and math.isfinite(value)):
                raise ValueError(f"thesis reward {f.name} must be a finite number, got {value!r}")

    def __call__(self, events: Mapping[str, np.ndarray], geodesic: np.ndarray, start_geodesic) -> np.ndarray:
        """``start_geodesic``: the start's distance to the goal (metres), one for all or one per robot."""
        frac = np.clip(np.asarray(geodesic, dtype=float) / np.maximum(start_geodesic, 1e-9), 0.0, 1.0)
        frac = np.where(np.isfinite(frac), frac, 1.0)
        reward = self.step_near + (self.step_far - self.step_near) * frac
        reward = reward + self.collision * events["collision"] + self.fall * events["fell"]
        return reward + self.goal * events["reached_goal"]


WORLD_OPTION_PREFIX = "thesis_"  # ThesisReward's fields as world options: thesis_collision, thesis_fall, ...


HANDLER_EVENT_KEYS = ("handler_collision", "near_miss", "handler_at_goal")  # the handler's bool events (handler on)


def detect_handler_events(counts: np.ndarray, gaps: np.ndarray, wall_gap: np.ndarray, harness: np.ndarray,
                          handler_xy: np.ndarray, goal_xy: np.ndarray, *, length: float, radius: float,
                          near_miss: float, arrival_margin: float, diverged: np.ndarray) -> dict[str, np.ndarray]:
    """The handler's events and measures of one macro-step for a batch of worlds.

    ``counts`` (B, T, S): its contact counts with walls and pedestrians at each of T physics steps (native
    contact sensors); ``gaps`` (B, T, P): the surface gap to each pedestrian body at each physics step (distance
    sensors, capped at their cutoff); ``wall_gap`` (B,): its centre's distance to the nearest wall at the macro's
    end; ``harness`` (B,): the harness tendon's length at the end. Returns ``handler_collision`` (it touched a
    wall or a pedestrian), ``near_miss`` (a pedestrian's body within ``near_miss`` metres of its body),
    ``handler_clearance`` (the smallest gap to a pedestrian during the macro or to a wall at its end, m),
    ``harness_tension`` (stretch beyond ``length``, m) and ``handler_at_goal`` (within ``length +
    arrival_margin`` of the goal)."""
    diverged = np.asarray(diverged, dtype=bool)
    gaps = np.asarray(gaps, dtype=float)
    pedestrian_gap = gaps.min(axis=(1, 2)) if gaps.shape[1] * gaps.shape[2] else np.full(len(diverged), np.inf)
    clearance = np.minimum(pedestrian_gap, np.asarray(wall_gap, dtype=float) - radius)
    tension = np.maximum(np.asarray(harness, dtype=float) - length, 0.0)
    to_goal = np.linalg.norm(np.asarray(handler_xy, dtype=float) - np.asarray(goal_xy, dtype=float), axis=-1)
    at_goal = to_goal < length + arrival_margin
    return {
        "handler_collision": obstacle_contact(counts) & ~diverged,
        "near_miss": (pedestrian_gap < near_miss) & ~diverged,
        "handler_at_goal": at_goal & ~diverged,
        "handler_clearance": np.where(np.isfinite(clearance), clearance, 0.0),
        "harness_tension": np.where(np.isfinite(tension), tension, 0.0),
    }
