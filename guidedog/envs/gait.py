"""Open-loop trot for the scaled quadruped: 4 macro-actions (6 with arcs) as precomputed control tables.

Each macro (forward, turn left, turn right, wait; with ``arcs=True`` also arc left and arc right) is a fixed
stretch of sim time whose actuator targets
are known in advance, so N robots can be stepped in C (``mujoco.batch`` / ``mujoco.rollout``) with no
Python per physics step. The trot: diagonal pairs (front_left + back_right, front_right + back_left) in
antiphase; per leg a yaw sweep (the stride), a lift (foot up on swing, push down on stance) and an
extend (radial reach). The phase starts at pi/2, so every yaw target is 0 at each macro boundary and
the lift/extend waves are identical in all moving macros: switching between them never jumps a target.
WAIT is the constant standing pose. An arc is the forward trot with a turn's rotational sweep added, so
the dog turns while it walks (a fraction of an on-the-spot turn a macro), as a guide dog steers round a
corner without stopping and swinging its handler about.

Calibrated at the default timestep (5 ms: 60 physics steps a 0.3 s macro) with the default robot
(``robot.DEFAULT_ARMATURE_FACTOR``) by ``benchmarks/gait.py``; speed and turn rate depend on both.
"""

from __future__ import annotations

import enum
import math
import numbers
from dataclasses import dataclass

import numpy as np
from dm_control import composer, mjcf

from guidedog.envs.robot import DEFAULT_ARMATURE_FACTOR, LEGS, Quadruped

NUM_ACTUATORS = 12
MAX_TIMESTEP = 0.005
"""Measured stability limit of the default robot (armature factor 6) with the default gait. At 5 ms: 0 falls
in 200 x 100 random macros (three seeds), <= 10 deg tilt, <= 0.3 cm/s drift standing after any macros. At
6 ms still no falls, but it creeps up to 2.7 cm/s standing after walking. The pure-similarity robot
(``armature_factor=1``) is stable only up to 3 ms (falls at 4 ms, all fall at 5 ms); this check does not
know which robot is used."""

# Per-leg signs, legs in robot.LEGS order (front_left, front_right, back_right, back_left).
# Yaw is about each hip's +z; a stance foot moves backwards (-x) when yaw * sign increases.
_FORWARD_SIGN = np.array([1.0, -1.0, -1.0, 1.0])
# Diagonal pairs: front_left + back_right in phase, front_right + back_left half a cycle later.
_PHASE_OFFSET = np.array([0.0, math.pi, 0.0, math.pi])

# Actuator ranges of the suite quadruped (kept by the scaling): yaw, lift, extend.
CTRL_RANGE = np.array([[-1.0, 1.0], [-1.0, 1.1], [-0.8, 0.8]])


class Macro(enum.IntEnum):
    """The agent's actions: the first :data:`BASIC_MACROS` always, the arcs with ``GaitConfig(arcs=True)``."""

    FORWARD = 0
    TURN_LEFT = 1
    TURN_RIGHT = 2
    WAIT = 3
    ARC_LEFT = 4
    ARC_RIGHT = 5


BASIC_MACROS = 4
"""The thesis's action set (FORWARD, TURN_LEFT, TURN_RIGHT, WAIT): every world without arcs."""


@dataclass(frozen=True)
class GaitConfig:
    """Timing and amplitudes of the trot, in actuator-target units (yaw: rad; lift/extend: tendon units).

    - ``forward_yaw`` / ``turn_yaw``: hip-yaw sweep amplitude of FORWARD (per-leg signs that push
      backwards on stance) and of the turns (one rotational sense for every leg).
    - ``stand_lift`` / ``stand_extend``: the standing pose (WAIT, and the centre of the waves).
    - ``lift``: foot raised by this on swing and pushed down by it on stance (lift = stand - lift sin).
    - ``extend``: radial reach added on swing (negative: the leg folds in to clear the ground).
    ``lift`` and ``extend`` are shared by all moving macros, so switching between them is smooth.
    - ``arcs``: add ARC_LEFT and ARC_RIGHT (6 macros; off: the thesis's 4); ``arc_yaw``: the rotational sweep
      an arc adds to FORWARD's (in turn_yaw's units).

    Defaults, measured at 5 ms by ``benchmarks/gait.py``: 0.275 m/s forward (8.3 cm a macro), +-91.5 deg/s
    turning (27.5 deg a macro) with < 0.5 mm drift, < 0.01 cm/s drift in WAIT, at most 8.9 deg tilt and 0 falls
    in 200 x 100 random macros (seeds 0, 1, 2). These are the old 2.5 ms default's figures (0.274 m/s, +-91
    deg/s, with forward_yaw 0.22 and turn_yaw 0.15 on the pure-similarity robot), so a macro does the same at
    half the physics steps. Two cycles a macro: one (60 steps a cycle) is clearly worse at 5 ms, with turns
    drifting 1.3-4.7 cm a macro and 14-31 deg tilts, or falls at larger amplitudes.
    """

    timestep: float = 0.005
    macro_duration: float = 0.3
    cycles_per_macro: int = 2
    forward_yaw: float = 0.26
    turn_yaw: float = 0.135
    stand_lift: float = 0.3
    lift: float = 0.6
    stand_extend: float = -0.3
    extend: float = -0.3
    arcs: bool = False
    arc_yaw: float = 0.075

    def __post_init__(self):
        if not 0 < self.timestep <= MAX_TIMESTEP:
            raise ValueError(
                f"timestep must be in (0, {MAX_TIMESTEP}] s (the scaled robot is unstable above), "
                f"got {self.timestep}"
            )
        if self.macro_duration <= 0:
            raise ValueError(f"macro_duration must be positive, got {self.macro_duration}")
        steps = self.macro_duration / self.timestep
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise ValueError(
                f"macro_duration ({self.macro_duration} s) must be a whole number of timesteps "
                f"({self.timestep} s); got {steps:.4f} steps"
            )
        if not isinstance(self.cycles_per_macro, numbers.Integral) or self.cycles_per_macro < 1:
            raise ValueError(f"cycles_per_macro must be a positive int, got {self.cycles_per_macro!r}")
        if round(steps) < 8 * self.cycles_per_macro:
            raise ValueError(
                f"{self.cycles_per_macro} cycles in {round(steps)} steps is too coarse: "
                "need >= 8 steps a cycle"
            )
        for name, lo, hi, value in (
            ("forward_yaw", 0.0, CTRL_RANGE[0, 1], abs(self.forward_yaw)),
            ("turn_yaw", 0.0, CTRL_RANGE[0, 1], abs(self.turn_yaw)),
            ("forward_yaw + arc_yaw", 0.0, CTRL_RANGE[0, 1], abs(self.forward_yaw) + abs(self.arc_yaw)),
            ("stand_lift - lift", *CTRL_RANGE[1], self.stand_lift - abs(self.lift)),
            ("stand_lift + lift", *CTRL_RANGE[1], self.stand_lift + abs(self.lift)),
            ("stand_extend - extend", *CTRL_RANGE[2], self.stand_extend - abs(self.extend)),
            ("stand_extend + extend", *CTRL_RANGE[2], self.stand_extend + abs(self.extend)),
        ):
            if not lo <= value <= hi:
                raise ValueError(f"{name} = {value} is outside the actuator range [{lo}, {hi}]")

    @property
    def steps_per_macro(self) -> int:
        return int(round(self.macro_duration / self.timestep))

    @property
    def num_macros(self) -> int:
        """How many macros the agent chooses from: 6 with arcs, else 4 (``Macro``'s first ones)."""
        return len(Macro) if self.arcs else BASIC_MACROS

    @property
    def macros(self) -> tuple[Macro, ...]:
        """The macros the agent chooses from, in index order."""
        return tuple(Macro)[:self.num_macros]


def stand_pose(cfg: GaitConfig = GaitConfig()) -> np.ndarray:
    """The (12,) control of the standing pose (WAIT), in actuator order."""
    row = np.zeros((len(LEGS), 3))
    row[:, 1] = cfg.stand_lift
    row[:, 2] = cfg.stand_extend
    return row.reshape(NUM_ACTUATORS)


def control_tables(cfg: GaitConfig = GaitConfig()) -> np.ndarray:
    """Controls for every physics step of every macro: (num_macros, steps_per_macro, 12), indexed by ``Macro``.

    Row k is applied for the step from t = k * timestep to (k + 1) * timestep; the tables are periodic,
    so row 0 of any macro continues row -1 of any moving macro with no jump in yaw.
    """
    n = cfg.steps_per_macro
    t = np.arange(n) * cfg.timestep
    phase = (2 * math.pi * cfg.cycles_per_macro / cfg.macro_duration) * t[:, None] + math.pi / 2
    phase = phase + _PHASE_OFFSET[None, :]  # (n, 4)
    sweep, wave = np.cos(phase), np.sin(phase)  # yaw 0 at phase pi/2; foot highest mid-swing
    lift = cfg.stand_lift - cfg.lift * wave
    extend = cfg.stand_extend + cfg.extend * wave

    yaw_sign = np.stack(
        [
            cfg.forward_yaw * _FORWARD_SIGN,  # FORWARD
            -cfg.turn_yaw * np.ones(len(LEGS)),  # TURN_LEFT: stance feet swept clockwise
            cfg.turn_yaw * np.ones(len(LEGS)),  # TURN_RIGHT
            np.zeros(len(LEGS)),  # WAIT
            cfg.forward_yaw * _FORWARD_SIGN - cfg.arc_yaw * np.ones(len(LEGS)),  # ARC_LEFT: forward + a left sweep
            cfg.forward_yaw * _FORWARD_SIGN + cfg.arc_yaw * np.ones(len(LEGS)),  # ARC_RIGHT
        ]
    )[:cfg.num_macros]  # (macros, 4 legs)
    tables = np.empty((cfg.num_macros, n, len(LEGS), 3))
    tables[..., 0] = yaw_sign[:, None, :] * sweep[None]
    tables[..., 1] = lift[None]
    tables[..., 2] = extend[None]
    tables[Macro.WAIT] = stand_pose(cfg).reshape(len(LEGS), 3)
    tables = tables.reshape(cfg.num_macros, n, NUM_ACTUATORS)
    lo = np.tile(CTRL_RANGE[:, 0], len(LEGS))
    hi = np.tile(CTRL_RANGE[:, 1], len(LEGS))
    return np.clip(tables, lo, hi)


def calibration_scene(
    cfg: GaitConfig = GaitConfig(),
    wall_distance: float | None = None,
    scale: float = 0.25,
    armature_factor: float = DEFAULT_ARMATURE_FACTOR,
) -> tuple[mjcf.RootElement, Quadruped]:
    """A flat floor, the robot as a free entity at the origin facing +x, and optionally a wall ahead.

    Built on composer's base ``Arena`` (its global options: elliptic cones, noslip), as the task's
    arena is, so that calibration holds there. The wall's near face is at x = ``wall_distance``.
    """
    arena = composer.Arena(name="calibration")
    arena.mjcf_model.option.timestep = cfg.timestep
    arena.mjcf_model.worldbody.add("geom", name="floor", type="plane", size=[20, 20, 0.1], rgba=[0.5] * 4)
    arena.mjcf_model.worldbody.add("light", pos=[0, 0, 3], dir=[0, 0, -1], directional=True)
    if wall_distance is not None:
        arena.mjcf_model.worldbody.add(
            "geom", name="wall", type="box", size=[0.05, 1.0, 0.25], pos=[wall_distance + 0.05, 0, 0.25]
        )
    robot = Quadruped(scale=scale, armature_factor=armature_factor)
    arena.add_free_entity(robot)
    return arena.mjcf_model, robot
