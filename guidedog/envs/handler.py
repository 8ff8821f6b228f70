"""The handler: the person at the other end of the harness, a body in the world that follows the dog.

Why: a guide dog guides a person. Without one, a policy that squeezes past a pedestrian or cuts a corner by a
wall scores full success while the person it leads would have walked into them. The handler is a person-sized
capsule on slide-x / slide-y joints driven by velocity actuators (as the pedestrians are, so walls and
pedestrians stop it by real MuJoCo contacts), joined to the dog by a harness of length ``handler_length``.

The model (one vectorised numpy controller, :class:`HandlerFollower`, shared by the dm_control task and the
batched simulator, set once per macro like the pedestrians' commands):

- **Delayed harness** (after Kim et al. 2023): the handler walks toward where the handle's end was ``handler_lag``
  seconds ago, carried on at the dog's part of the handle's motion then (its step, and the swing its walk gave the
  handle: a person who feels the handle late and expects it to keep moving), at most ``handler_speed`` m/s.
  (``handler_carry="handle"``, the model before the twenty-third session, carried it on at the handle's own
  velocity. The handle pivots toward the handler, so the handler's own sideways step moved the handle, which it then
  followed on: beside a dog that stood still it kept circling it at a few cm/s until a wall or a pedestrian stopped
  it.) So in a steady walk it keeps the harness length exactly, and the delay shows where the dog changes what it
  does: the harness goes taut for a moment when the dog sets off, the handler overshoots when it stops, and keeps
  going the old way for a moment after a turn. The handle is rigid in length and pivots where it meets the harness:
  its end lies ``handler_length`` from the dog along the line to the handler, turned toward the handler's side of
  the dog (``handler_side``: behind, left or right, 45 degrees behind abeam) by up to ``handler_side_rate`` radians
  per metre the dog walks forward. So a turn in place leaves the handler where it stands, and a walk pulls it in
  behind, cutting corners as a towed body does.
- **Taut or slack** (Xiao et al. 2021): the harness is a MuJoCo spatial tendon from the dog's IMU site to the
  handler, a spring with a dead band: slack up to ``handler_length``, beyond it a pull of
  ``handler_stiffness`` newtons per metre on both (DeFazio et al. 2023 measure such tug forces). The stretch
  beyond the length is the harness tension the world reports; the pull is what slows a dog whose handler is
  held back (the fast body's actuators push with at most 4 N, so 10 N/m stalls it 0.4 m past the length).
- The handler and the dog do not collide (contact exclusions: a person steps around their own dog); its geom
  is in the robot's geom group, so the dog's LiDAR does not see it, and the top-down camera does.

``HandlerConfig(handler=False)`` (the default) builds none of it: the world is bit for bit the one without.
"""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass

import numpy as np
from dm_control import composer, mjcf

from guidedog.envs.events import HANDLER_EVENT_KEYS, detect_handler_events, egocentric, rotate
from guidedog.envs.robot import ROBOT_GEOM_GROUP

HANDLER_SIDES = ("behind", "left", "right")
HANDLER_CARRY = ("dog", "handle")  # whose velocity carries the delayed handle on (HandlerConfig.handler_carry)
# the direction from the dog to its handler, in the dog's frame (radians from straight ahead, counter-clockwise)
SIDE_ANGLES = {"behind": np.pi, "left": 0.75 * np.pi, "right": -0.75 * np.pi}
HANDLER_HEIGHT = 1.7
HANDLER_MASS = 70.0
HANDLER_FORCE = 400.0  # N: the actuators' force limit (a pedestrian's)
GAP_CUTOFF = 1.0  # m: the distance sensors report surface gaps up to this (farther reads as this)
PATH_STEP = 0.25  # m: the handler's path is measured between points this far apart (finer: the gait's jitter)
SWING_DEADBAND = 0.01  # m a macro: forward motion below this (waiting, turning in place: gait jitter) swings nothing
PLACE_MARGIN = 0.03  # m: a reset places the handler at least this far off walls (beyond its radius)
HANDLER_KEYS = ("handler_position", "handler_velocity", "harness_tension", "handler_clearance", "handler_step",
                "handler_turn", *HANDLER_EVENT_KEYS)  # what the world emits with the handler on, each (B, k)
HANDLER_SHAPES = {"handler_position": 2, "handler_velocity": 2, "harness_tension": 1, "handler_clearance": 1,
                  "handler_step": 1, "handler_turn": 1, **dict.fromkeys(HANDLER_EVENT_KEYS, 1)}
PLACE_ANGLES = np.radians(np.concatenate([[0.0], np.repeat(np.arange(15, 181, 15), 2) * np.tile([1, -1], 12)]))


@dataclass(frozen=True)
class HandlerConfig:
    """The handler's knobs (world options of the same names; all off unless ``handler=True``).

    handler: put the handler in the world. handler_radius: its capsule's radius (m). handler_length: the
    harness length L (m), dog's IMU site to the handler's centre. handler_side: where it walks (behind, left,
    right). handler_lag: how long ago (s) the handle was where it walks to. handler_speed: its top speed (m/s).
    handler_stiffness: the taut harness's pull per metre of stretch (N/m; 0: it never slows the dog).
    handler_side_rate: how fast the handle swings to the handler's side (radians per metre the dog walks).
    handler_carry: whose velocity at that time carries the delayed handle on: the dog's (default) or the
    handle's own (the model before; it drifts around a dog that stands still).
    near_miss_distance: a pedestrian's body this close (m) to the handler's is a near miss. arrival_margin:
    team arrival needs the handler within handler_length + this (m) of the goal. handler_shield: the world
    replaces a macro whose predicted handler path meets a pedestrian or a wall (:mod:`guidedog.envs.shield`),
    predicting shield_horizon macros ahead and asking for shield_margin (m) of clearance.
    """

    handler: bool = False
    handler_radius: float = 0.2
    handler_length: float = 0.7
    handler_side: str = "behind"
    handler_lag: float = 0.3
    handler_speed: float = 1.2
    handler_stiffness: float = 10.0
    handler_side_rate: float = 0.5
    near_miss_distance: float = 0.3
    arrival_margin: float = 0.3
    handler_carry: str = "dog"
    handler_shield: bool = False
    shield_horizon: int = 3
    shield_margin: float = 0.05

    def __post_init__(self):
        for name in ("handler", "handler_shield"):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(f"'{name}' must be True or False, got {getattr(self, name)!r}")
        if self.handler_shield and not self.handler:
            raise ValueError("'handler_shield' needs handler=on (it shields the handler)")
        horizon = self.shield_horizon
        if isinstance(horizon, bool) or not isinstance(horizon, numbers.Integral) or not 2 <= horizon <= 20:
            raise ValueError(f"'shield_horizon' must be a whole number of macros in [2, 20], got {horizon!r}")
        if self.handler_carry not in HANDLER_CARRY:
            raise ValueError(f"'handler_carry' must be one of {', '.join(HANDLER_CARRY)}, got {self.handler_carry!r}")
        if self.handler_side not in HANDLER_SIDES:
            raise ValueError(f"'handler_side' must be one of {', '.join(HANDLER_SIDES)}, got {self.handler_side!r}")
        bounds = {"handler_radius": (0.05, 0.5), "handler_length": (0.3, 3.0), "handler_lag": (0.0, 5.0),
                  "handler_speed": (0.1, 5.0), "handler_stiffness": (0.0, 1e4), "handler_side_rate": (0.0, 100.0),
                  "near_miss_distance": (0.0, GAP_CUTOFF), "arrival_margin": (0.0, 10.0), "shield_margin": (0.0, 1.0)}
        for name, (lo, hi) in bounds.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not lo <= value <= hi:
                raise ValueError(f"'{name}' must be a number in [{lo:g}, {hi:g}], got {value!r}")
        if self.handler_length < self.handler_radius + 0.2:
            raise ValueError(f"'handler_length' ({self.handler_length:g} m) must leave room for the handler's "
                             f"radius ({self.handler_radius:g} m) and the dog: at least radius + 0.2 m")

    @classmethod
    def option_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @property
    def on(self) -> bool:
        return bool(self.handler)


class Handler(composer.Entity):
    """A person as a capsule that slides in x and y; ``ctrl`` is its commanded velocity (m/s); a site
    "harness" at the height of the dog's IMU site, where the harness tendon ends."""

    def _build(self, name: str = "handler", radius: float = 0.2, height: float = HANDLER_HEIGHT,
               mass: float = HANDLER_MASS, harness_height: float = 0.15, max_force: float = HANDLER_FORCE):
        self._mjcf_root = mjcf.RootElement(model=name)
        self._body = self._mjcf_root.worldbody.add("body", name="body")
        self._joints = [self._body.add("joint", name=f"slide_{axis}", type="slide", axis=vec, damping=0.0)
                        for axis, vec in (("x", (1, 0, 0)), ("y", (0, 1, 0)))]
        # bottom 2 cm above the floor (no floor contact, as a pedestrian); group 2: the dog's LiDAR does not see it
        half = (height - 0.02) / 2 - radius
        self._geom = self._body.add(
            "geom", name="body", type="capsule", size=(radius, half), pos=(0, 0, 0.02 + (height - 0.02) / 2),
            mass=mass, rgba=(0.25, 0.45, 0.85, 1), group=ROBOT_GEOM_GROUP, friction=(0.3, 0.005, 0.0001),
        )
        self._site = self._body.add("site", name="harness", pos=(0, 0, harness_height), size=(0.02,), group=5)
        kv = mass / 0.05  # 50 ms velocity time constant, a pedestrian's
        self._actuators = [
            self._mjcf_root.actuator.add("velocity", name=f"v{j.name[-1]}", joint=j, kv=kv, ctrlrange=(-5, 5),
                                         forcerange=(-max_force, max_force), forcelimited=True, ctrllimited=True)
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

    @property
    def harness_site(self):
        return self._site


def wall_distance(xy: np.ndarray, walls: np.ndarray, extent, cell_size: float, world: np.ndarray | None = None,
                  reach: int = 2) -> np.ndarray:
    """Distance (m) from world points (..., 2) to the nearest wall cell of the grid ``walls`` (R, C), or of
    ``walls[world]`` for (B, R, C) grids, exact up to ``reach`` cells (farther reads as ``reach`` cells);
    outside the grid counts as wall. The arena's centre is the origin, x along columns, y against rows."""
    walls = np.asarray(walls, dtype=bool)
    xy = np.asarray(xy, dtype=float)
    col = (xy[..., 0] + extent[0] / 2) / cell_size
    row = (extent[1] / 2 - xy[..., 1]) / cell_size
    base_r, base_c = np.floor(row), np.floor(col)
    fr, fc = row - base_r, col - base_c  # where in its cell the point lies
    rows, cols = walls.shape[-2:]
    padded = np.pad(walls, [(0, 0)] * (walls.ndim - 2) + [(reach, reach)] * 2, constant_values=True)
    offsets = np.arange(-reach, reach + 1)
    # the gap along one axis to cell (base + o): o < 0 -> frac + (-o - 1), o = 0 -> none, o > 0 -> (1 - frac) + o - 1
    gap_r = np.where(offsets < 0, fr[..., None] - offsets - 1, np.where(offsets > 0, offsets - fr[..., None], 0.0))
    gap_c = np.where(offsets < 0, fc[..., None] - offsets - 1, np.where(offsets > 0, offsets - fc[..., None], 0.0))
    r = np.clip(base_r, -reach, rows + reach - 1).astype(np.int64)[..., None, None] + reach + offsets[:, None]
    c = np.clip(base_c, -reach, cols + reach - 1).astype(np.int64)[..., None, None] + reach + offsets[None, :]
    r, c = np.clip(r, 0, padded.shape[-2] - 1), np.clip(c, 0, padded.shape[-1] - 1)
    if walls.ndim == 2:
        patch = padded[r, c]
    else:
        world = np.zeros(xy.shape[:-1], np.int64) if world is None else np.broadcast_to(world, xy.shape[:-1])
        patch = padded[np.asarray(world)[..., None, None], r, c]
    dist = np.where(patch, np.hypot(gap_r[..., :, None], gap_c[..., None, :]), np.inf).min(axis=(-2, -1))
    inside = (base_r >= 0) & (base_r < rows) & (base_c >= 0) & (base_c < cols)
    return np.where(inside, np.minimum(dist, reach), 0.0) * cell_size


def side_direction(yaw: np.ndarray, side: str) -> np.ndarray:
    """(B, 2) world-frame unit vectors from each dog toward where its handler walks."""
    angle = np.asarray(yaw, dtype=float) + SIDE_ANGLES[side]
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def place_handler(dog_xy: np.ndarray, yaw: float, cfg: HandlerConfig, wall_clearance, pedestrians: np.ndarray,
                  pedestrian_radius: float) -> np.ndarray:
    """Where a reset puts one dog's handler: on its side at the harness length, or, where walls or pedestrians
    leave no room there, the nearest direction (15-degree steps, either way) and then the shortest pulls (down
    to half the length) that do. ``wall_clearance(points (K, 2)) -> (K,)`` metres to the nearest wall; no wall
    may lie between the dog and the handler. No random draw: the episode's streams stay those of the world
    without a handler. If nothing fits, the nominal place."""
    dog_xy = np.asarray(dog_xy, dtype=float)
    angles = float(yaw) + SIDE_ANGLES[cfg.handler_side] + PLACE_ANGLES
    directions = np.stack([np.cos(angles), np.sin(angles)], axis=-1)  # (K, 2)
    t = np.linspace(0.2, 1.0, 9)
    for fraction in (1.0, 0.85, 0.7, 0.5):
        points = dog_xy + fraction * cfg.handler_length * directions
        ok = wall_clearance(points) >= cfg.handler_radius + PLACE_MARGIN
        line = dog_xy + t[None, :, None] * (points - dog_xy)[:, None, :]  # (K, 9, 2) along the harness
        ok &= (wall_clearance(line.reshape(-1, 2)).reshape(line.shape[:2]) > PLACE_MARGIN).all(axis=1)
        if len(pedestrians):
            gap = np.linalg.norm(points[:, None, :] - np.asarray(pedestrians)[None], axis=-1).min(axis=1)
            ok &= gap >= pedestrian_radius + cfg.handler_radius + 0.1
        if ok.any():
            return points[int(np.argmax(ok))]
    return dog_xy + cfg.handler_length * directions[0]


class HandlerFollower:
    """The delayed-harness follower for ``num_envs`` dogs (module docstring): per-sub-env state and the velocity
    command of each macro, vectorised over sub-envs.

    State: the handle end's positions at the last macro starts and the dog's part of each one's motion (newest
    first, as deep as the lag needs), the dog's position at the last macro start (how far it walked: the handle's
    swing), and the handler's path so far (the last point and heading it was measured at: smoothness)."""

    def __init__(self, cfg: HandlerConfig, num_envs: int, macro_duration: float):
        self.cfg, self.num_envs, self.dt = cfg, int(num_envs), float(macro_duration)
        # the target is the handle end at (macro end - lag), ``back`` samples before the newest (negative:
        # extrapolated from the last two), carried on by lag at its velocity then (from one sample further back)
        self.back = cfg.handler_lag / self.dt - 1.0
        depth = max(3, int(np.floor(max(self.back + 1.0, 0.0))) + 2)
        self.handles = np.zeros((self.num_envs, depth, 2))
        self.carries = np.zeros((self.num_envs, depth, 2))  # what the dog moved the handle by, each macro
        self.dog_prev = np.zeros((self.num_envs, 2))
        self.path_xy = np.zeros((self.num_envs, 2))
        self.path_heading = np.full(self.num_envs, np.nan)

    def reset(self, ids: np.ndarray, dog_xy: np.ndarray, handler_xy: np.ndarray) -> None:
        """Sub-envs ``ids`` start an episode: the handle has always been where the handler stands."""
        ids = np.asarray(ids, dtype=np.int64)
        self.handles[ids] = np.asarray(handler_xy, dtype=float)[:, None, :]
        self.carries[ids] = 0.0
        self.dog_prev[ids] = dog_xy
        self.path_xy[ids] = handler_xy
        self.path_heading[ids] = np.nan

    def commands(self, dog_xy: np.ndarray, yaw: np.ndarray, handler_xy: np.ndarray) -> np.ndarray:
        """(N, 2) velocity commands (m/s, world frame) for this macro, from every sub-env's dog position (N, 2),
        heading (N,) and handler position (N, 2) at its start; advances the handle's history."""
        cfg = self.cfg
        away = handler_xy - dog_xy
        dist = np.linalg.norm(away, axis=-1, keepdims=True)
        side = side_direction(yaw, cfg.handler_side)
        u = np.where(dist > 1e-6, away / np.maximum(dist, 1e-12), side)
        # swing the handle toward the handler's side, by at most side_rate radians per metre the dog walked forward
        # (beyond SWING_DEADBAND a macro: a dog that waits or turns in place, its gait jittering, swings nothing)
        forward = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
        walked = np.maximum(((dog_xy - self.dog_prev) * forward).sum(axis=-1) - SWING_DEADBAND, 0.0)
        angle = np.arctan2(u[:, 0] * side[:, 1] - u[:, 1] * side[:, 0], (u * side).sum(axis=-1))
        turn = np.clip(angle, -cfg.handler_side_rate * walked, cfg.handler_side_rate * walked)
        u = rotate(u, turn)
        # the dog's part of the handle's motion: the last handle, carried by the dog's step and swung as it walked
        moved = dog_xy + rotate(self.handles[:, 0] - self.dog_prev, turn)
        self.carries[:, 1:] = self.carries[:, :-1].copy()
        self.carries[:, 0] = moved - self.handles[:, 0]
        self.handles[:, 1:] = self.handles[:, :-1].copy()
        self.handles[:, 0] = dog_xy + cfg.handler_length * u
        self.dog_prev[...] = dog_xy
        step = self.delayed_handle() - handler_xy
        length = np.linalg.norm(step, axis=-1, keepdims=True)
        reach = cfg.handler_speed * self.dt
        return step / self.dt * np.minimum(1.0, reach / np.maximum(length, 1e-12))

    def delayed_handle(self) -> np.ndarray:
        """(N, 2) where the handler aims to be at this macro's end: where the handle's end was ``handler_lag``
        seconds before, carried on for ``handler_lag`` at the dog's part of the handle's motion then (its step and
        the swing its walk gave; ``handler_carry="handle"``: the handle's own motion)."""
        if self.cfg.handler_carry == "dog":
            velocity = self._at(self.carries, self.back)  # metres a macro
        else:
            velocity = self._at(self.handles, self.back) - self._at(self.handles, self.back + 1.0)
        return self._at(self.handles, self.back) + (self.cfg.handler_lag / self.dt) * velocity

    @staticmethod
    def _at(h: np.ndarray, back: float) -> np.ndarray:
        """A history (N, depth, 2) ``back`` macros before its newest sample (linear in between; before the newest
        ones, extrapolated from the last two)."""
        if back <= 0.0:
            return h[:, 0] + (-back) * (h[:, 0] - h[:, 1])
        i = int(np.floor(back))
        f = back - i
        return (1.0 - f) * h[:, i] + f * h[:, i + 1]

    def path_step(self, ids: np.ndarray, handler_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The handler's path since the last measured point, for sub-envs ``ids``: (metres walked (K,), absolute
        heading change (K,) radians). A point counts once the handler is ``PATH_STEP`` from the last one."""
        ids = np.asarray(ids, dtype=np.int64)
        delta = handler_xy - self.path_xy[ids]
        step = np.linalg.norm(delta, axis=-1)
        moved = np.isfinite(step) & (step >= PATH_STEP)
        heading = np.arctan2(delta[:, 1], delta[:, 0])
        previous = self.path_heading[ids]
        change = np.abs(np.angle(np.exp(1j * (heading - np.nan_to_num(previous)))))
        turn = np.where(moved & np.isfinite(previous), change, 0.0)
        self.path_heading[ids] = np.where(moved, heading, previous)
        self.path_xy[ids] = np.where(moved[:, None], handler_xy, self.path_xy[ids])
        return np.where(moved, step, 0.0), turn

    def get_state(self) -> dict:
        return {"handles": self.handles.copy(), "carries": self.carries.copy(), "dog_prev": self.dog_prev.copy(),
                "path_xy": self.path_xy.copy(),
                "path_heading": self.path_heading.copy()}

    def set_state(self, state: dict) -> None:
        for name in ("handles", "dog_prev", "path_xy", "path_heading"):
            getattr(self, name)[...] = state[name]
        # a checkpoint from before handler_carry (whose runs carry the handle's own motion on): the handle's steps
        h = np.asarray(state["handles"])
        self.carries[...] = state["carries"] if "carries" in state else np.concatenate(
            [h[:, :-1] - h[:, 1:], np.zeros_like(h[:, :1])], axis=1)


def handler_observation(follower: HandlerFollower, ids: np.ndarray, dog_xy: np.ndarray, heading: np.ndarray,
                        handler_xy: np.ndarray, handler_velocity: np.ndarray, counts: np.ndarray, gaps: np.ndarray,
                        harness: np.ndarray, wall_gap: np.ndarray, goal_xy: np.ndarray,
                        diverged: np.ndarray) -> dict[str, np.ndarray]:
    """The handler's keys at the end of a macro for sub-envs ``ids`` (the task and the simulator both call
    this): its position and velocity in the dog's frame (x forward, y left), the harness tension, its
    clearance, the path it walked (metres and absolute heading change, for smoothness) and its events
    (:func:`~guidedog.envs.events.detect_handler_events`); each (K, k), the events bool."""
    cfg = follower.cfg
    events = detect_handler_events(counts, gaps, wall_gap, harness, handler_xy, goal_xy, length=cfg.handler_length,
                                   radius=cfg.handler_radius, near_miss=cfg.near_miss_distance,
                                   arrival_margin=cfg.arrival_margin, diverged=diverged)
    step, turn = follower.path_step(ids, handler_xy)
    return {
        "handler_position": egocentric(handler_xy - dog_xy, heading),
        "handler_velocity": egocentric(handler_velocity, heading),
        "harness_tension": events["harness_tension"][:, None],
        "handler_clearance": events["handler_clearance"][:, None],
        "handler_step": step[:, None],
        "handler_turn": turn[:, None],
        **{k: events[k][:, None] for k in HANDLER_EVENT_KEYS},
    }
