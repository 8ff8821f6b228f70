"""Walkers the world can carry, behind one small interface: ``body="quadruped"`` (default) or ``body="fast"``.

A body says how the world builds it (the composer entity and the physics timestep), where its pose lives in
``qpos``, and what controls play one macro. The world, the dm_control task and the batched simulator call only
this interface, so everything else (arena, pedestrians, LiDAR, contact sensors, events, rewards, transforms) is
the same code for both bodies, as dm_control's locomotion tasks swap walkers without touching the task.
"""

from __future__ import annotations

import numpy as np

from guidedog.envs.events import rotate
from guidedog.envs.fast_body import SUBSTEPS, FastBody, FastMotion
from guidedog.envs.gait import GaitConfig, Macro, control_tables
from guidedog.envs.robot import Quadruped

BODIES = ("quadruped", "fast")


def yaw_quat(yaw) -> np.ndarray:
    """wxyz quaternion(s) of a rotation by ``yaw`` radians about +z; ``yaw`` scalar -> (4,), (N,) -> (N, 4)."""
    yaw = np.asarray(yaw, dtype=float)
    zero = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), zero, zero, np.sin(yaw / 2)], axis=-1)


class QuadrupedBody:
    """The scaled quadruped on a free joint, driven by the open-loop trot's precomputed control tables."""

    name = "quadruped"
    free_joint = True
    noisy = False  # draws nothing from the episode's random stream

    def __init__(self, gait: GaitConfig):
        self.gait = gait
        self.timestep = gait.timestep
        self.steps_per_macro = gait.steps_per_macro
        self.tables = control_tables(gait)

    def entity(self) -> Quadruped:
        return Quadruped()

    def standing_qpos(self, xy, yaw: float, standing_height: float) -> np.ndarray:
        """The free joint's 7 values standing at ``xy`` facing ``yaw``."""
        return np.concatenate([np.asarray(xy, float), [standing_height], yaw_quat(yaw)])

    @staticmethod
    def pose(qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 7) free-joint qpos -> xy (N, 2), wxyz quaternion (N, 4)."""
        return qpos[:, :2], qpos[:, 3:7]

    def macro(self, actions: np.ndarray, qpos: np.ndarray, previous: np.ndarray, normals: np.ndarray,
              contact: np.ndarray) -> tuple[np.ndarray, None]:
        """(N, steps_per_macro, 12) actuator targets of the macros ``actions``, and no velocity to set."""
        return self.tables[actions], None

    def wait_controls(self) -> np.ndarray:
        return self.tables[Macro.WAIT]


class FastBodyDriver:
    """The fast body (:mod:`guidedog.envs.fast_body`): each macro draws a displacement from :class:`FastMotion`;
    the joints' velocities are set at the macro's start to cover it in the macro's duration, and the velocity
    actuators hold them, so in free space the body moves exactly that far (no force is needed to hold a
    velocity). Walls and pedestrians slow or stop it by contact within the macro; the actuators push back with
    at most ``fast_body.PUSH`` newtons, about what the quadruped's legs push with. It is a kinematic walker in
    a dynamic world, as PointNav's kinematic simulators are (Truong et al., CoRL 2022).
    """

    name = "fast"
    free_joint = False
    noisy = True  # draws the macro noise from the episode's random stream at reset

    def __init__(self, gait: GaitConfig, motion: FastMotion | None = None):
        self.gait = gait
        self.motion = motion or FastMotion.fitted(arcs=gait.arcs)
        if self.motion.num_macros != gait.num_macros:
            raise ValueError(f"the fast body's motion model has {self.motion.num_macros} macros, the gait "
                             f"{gait.num_macros} (arcs={gait.arcs})")
        self.steps_per_macro = SUBSTEPS
        self.timestep = gait.macro_duration / SUBSTEPS

    def entity(self) -> FastBody:
        return FastBody(timestep=self.timestep)

    def standing_qpos(self, xy, yaw: float, standing_height: float) -> np.ndarray:
        """The planar joints' values (x, y, yaw) at ``xy`` facing ``yaw``."""
        return np.array([*np.asarray(xy, float), float(yaw)])

    @staticmethod
    def pose(qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) planar qpos -> xy (N, 2), wxyz quaternion (N, 4)."""
        return qpos[:, :2], yaw_quat(qpos[:, 2])

    def macro(self, actions: np.ndarray, qpos: np.ndarray, previous: np.ndarray, normals: np.ndarray,
              contact: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, steps, 3) velocity commands (x, y in m/s, world frame; yaw in rad/s), held over the macro, and the
        (N, 3) joint velocities to start it with (the same).

        ``qpos`` (N, 3) the joints at the macro's start, ``previous`` (N,) the macro before, ``normals`` (N, 3)
        the episode's standard-normal draws for this macro, ``contact`` (N,) whether the macro before collided."""
        move = self.motion.displacement(previous, actions, normals, contact)  # (N, 3) forward, lateral, yaw
        velocity = np.concatenate([rotate(move[:, :2], qpos[:, 2]), move[:, 2:]], axis=-1) / self.gait.macro_duration
        return np.repeat(velocity[:, None, :], self.steps_per_macro, axis=1), velocity

    def wait_controls(self) -> np.ndarray:
        return np.zeros((self.steps_per_macro, 3))


def make_body(name: str, gait: GaitConfig, motion: FastMotion | None = None) -> QuadrupedBody | FastBodyDriver:
    """The body called ``name`` ("quadruped" or "fast"); ``motion`` replaces the fast body's fitted model."""
    if name == "quadruped":
        if motion is not None:
            raise ValueError("a motion model applies to body='fast' only")
        return QuadrupedBody(gait)
    if name == "fast":
        return FastBodyDriver(gait, motion)
    raise ValueError(f"unknown body {name!r}; known bodies: {', '.join(BODIES)}")
