"""The handler shield: a macro whose predicted handler path meets a pedestrian or a wall is not played; WAIT
(or, where waiting is unsafe too, the safest macro) is played instead.

Why: most of a trained dog's handler collisions happen beside pedestrians (docs/handler.md), where the learnt
policy cannot see far enough ahead to keep its person clear. Kim et al. (2023) cut a guide robot's collisions
by shielding its actions with a model of how the person follows the harness. This is a post-posed shield
(Alshiekh et al., 2018): the world plays the replacement, so any policy walks with it (PPO, DQN, tabular Q, a
script) and a learner trained with it on sees the shield as part of the world.

The prediction, every macro, for every sub-env and every macro it could play (one numpy pass):

- the dog moves as the fast body's motion model (fitted on the quadruped, :class:`FastMotion`, its means) says
  that macro moves it, then waits for the rest of the horizon;
- the handler follows by the delayed-harness controller itself (:class:`HandlerFollower`, on a copy of its
  state), one command a macro, moving the commanded distance;
- pedestrians carry on at their present velocity (what a robot that tracks people would assume).

A macro's own handler command is set at the macro's start, before the dog moves, so what the dog does now
changes where its handler walks from the next macro on: the clearance that decides is the handler's, over the
segments from the end of this macro to the end of the horizon, against every pedestrian (body to body) and wall.
What the world knows exactly (pedestrians' positions and velocities, the walls) the shield uses; a real robot
would need to sense them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from guidedog.envs.events import rotate
from guidedog.envs.fast_body import FastMotion
from guidedog.envs.gait import Macro
from guidedog.envs.handler import HandlerConfig, HandlerFollower

__all__ = ["HandlerShield"]


@dataclass
class HandlerShield:
    """Predicts each macro's handler clearance and replaces unsafe macros.

    motion: the dog's per-macro motion (its means are used). cfg, macro_duration: the handler's model.
    horizon: macros predicted (at least 2: the first only sets up the handler's next command). margin: the
    clearance (m, beyond touching) a macro must keep to be played. substeps: points checked on each predicted
    segment of the handler's path."""

    motion: FastMotion
    cfg: HandlerConfig
    macro_duration: float
    horizon: int = 3
    margin: float = 0.05
    substeps: int = 3

    @classmethod
    def of(cls, cfg: HandlerConfig, macro_duration: float, arcs: bool) -> HandlerShield:
        """The shield ``cfg`` asks for (its ``shield_horizon`` and ``shield_margin``), the dog's motion the fast
        body's model of the quadruped's ``arcs`` or basic macros."""
        return cls(FastMotion.fitted(arcs=arcs, noise=False), cfg, macro_duration, int(cfg.shield_horizon),
                   float(cfg.shield_margin))

    @property
    def num_macros(self) -> int:
        return self.motion.num_macros

    def clearances(self, previous: np.ndarray, contact: np.ndarray, dog_xy: np.ndarray, yaw: np.ndarray,
                   handler_xy: np.ndarray, follower: HandlerFollower, ped_xy: np.ndarray, ped_vel: np.ndarray,
                   ped_radius: float, wall_clearance: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """(N, M) the handler's predicted least clearance (m; below 0: they touch) if each sub-env plays each of
        its M macros now and then waits. ``previous`` (N,) the macro before, ``contact`` (N,) whether it collided,
        ``dog_xy`` (N, 2), ``yaw`` (N,), ``handler_xy`` (N, 2), ``follower`` the world's (read, not changed),
        ``ped_xy`` / ``ped_vel`` (N, P, 2), ``wall_clearance(points (N, M, K, 2)) -> (N, M, K)`` metres to the
        nearest wall."""
        n, m, dt = len(dog_xy), self.num_macros, self.macro_duration
        model = HandlerFollower(self.cfg, n * m, dt)  # the world's follower, one copy per (sub-env, macro)
        model.set_state({k: np.repeat(v, m, axis=0) for k, v in follower.get_state().items()})
        dog = np.repeat(np.asarray(dog_xy, dtype=float), m, axis=0)
        heading = np.repeat(np.asarray(yaw, dtype=float), m, axis=0)
        handler = np.repeat(np.asarray(handler_xy, dtype=float), m, axis=0)
        handler = handler + model.commands(dog, heading, handler) * dt  # this macro: set before the dog moves
        macros = np.tile(np.arange(m), n)
        dog, heading = self._move(dog, heading, np.repeat(previous, m), macros, np.repeat(contact, m))
        wait = np.full(n * m, int(Macro.WAIT))
        points = []
        t = np.arange(1, self.substeps + 1) / self.substeps
        for k in range(1, self.horizon):
            start = handler
            handler = handler + model.commands(dog, heading, handler) * dt
            points.append((start[:, None] + t[None, :, None] * (handler - start)[:, None], k + t))
            dog, heading = self._move(dog, heading, macros if k == 1 else wait, wait, np.zeros(n * m, bool))
        path = np.concatenate([p for p, _ in points], axis=1).reshape(n, m, -1, 2)  # (N, M, K, 2)
        times = np.concatenate([t for _, t in points]) * dt  # (K,) seconds from now
        gap = wall_clearance(path) - self.cfg.handler_radius
        if np.shape(ped_xy)[1]:
            future = ped_xy[:, None, :, :] + times[:, None, None] * ped_vel[:, None, :, :]  # (N, K, P, 2)
            dist = np.linalg.norm(path[:, :, :, None, :] - future[:, None], axis=-1).min(axis=-1)  # (N, M, K)
            gap = np.minimum(gap, dist - self.cfg.handler_radius - ped_radius)
        return gap.min(axis=-1)

    def _move(self, xy, heading, previous, macros, contact):
        move = self.motion.displacement(previous, macros, np.zeros((len(xy), 3)), contact)
        return xy + rotate(move[:, :2], heading), heading + move[:, 2]

    def choose(self, actions: np.ndarray, clearance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the macros to play (N,), which were replaced (N,) bool): a macro that keeps ``margin`` of clearance is
        played; one that does not is replaced by WAIT if WAIT keeps it, else by the macro of the most clearance
        among those that do. Where none does, the policy's macro is played: the shield has nothing safer to
        offer, and waiting in contact would hold the team there."""
        actions = np.asarray(actions, dtype=np.int64)
        rows = np.arange(len(actions))
        safe = clearance >= self.margin
        wait = int(Macro.WAIT)
        fallback = np.where(safe[:, wait], wait, np.where(safe, clearance, -np.inf).argmax(axis=1))
        replace = ~safe[rows, actions] & safe.any(axis=1)
        return np.where(replace, fallback, actions), replace
