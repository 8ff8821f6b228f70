"""Reward transforms: the thesis's scheme (its one implementation is :class:`guidedog.envs.events.ThesisReward`)
and potential-based progress shaping. They overwrite "reward" by default, so put
:class:`~guidedog.envs.transforms.EpisodeStatistics` after them for its "return" to count the reward the learner
sees."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from guidedog.envs.events import ThesisReward
from guidedog.envs.layout import Layout
from guidedog.envs.transforms._common import as_float32, as_keys, check_distance, check_finite, require

__all__ = ["ClearanceReward", "GuideDogReward", "HandlerReward", "ProgressReward"]


class _EventReward(Transform):
    """Shared plumbing of the reward transforms: key handling, reward spec, offline ``forward``."""

    def __init__(
        self,
        distance_key: NestedKey,
        collision_key: NestedKey,
        fall_key: NestedKey,
        goal_key: NestedKey,
        out_keys: NestedKey | Sequence[NestedKey],
        extra_in_keys: Sequence[NestedKey] = (),
    ):
        out_keys = as_keys(out_keys)
        if len(out_keys) != 1:
            raise ValueError(f"{type(self).__name__} writes one reward key, got out_keys={out_keys}")
        super().__init__(in_keys=[distance_key, collision_key, fall_key, goal_key, *extra_in_keys], out_keys=out_keys)
        self.distance_key, self.collision_key, self.fall_key, self.goal_key = self.in_keys[:4]

    def _events(self, next_tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        where = "next tensordict (the step's events)"
        return tuple(
            require(next_tensordict, key, self, where).to(torch.float64)
            for key in (self.collision_key, self.fall_key, self.goal_key)
        )

    def _distance(self, tensordict: TensorDictBase, where: str) -> torch.Tensor:
        return as_float32(require(tensordict, self.distance_key, self, where)).to(torch.float64)

    def _write(self, next_tensordict: TensorDictBase, reward: torch.Tensor) -> TensorDictBase:
        out_key = self.out_keys[0]
        previous = next_tensordict.get(out_key, None)
        dtype = previous.dtype if previous is not None and previous.is_floating_point() else torch.float32
        next_tensordict.set(out_key, reward.to(dtype))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline use: recompute the reward of stored transitions (``tensordict`` with a "next" entry)."""
        next_tensordict = require(tensordict, "next", self, "transition tensordict")
        tensordict.set("next", self._step(tensordict, next_tensordict))
        return tensordict

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        out_key = self.out_keys[0]
        existing = reward_spec[out_key] if out_key in reward_spec.keys(True, True) else None
        shape = existing.shape if existing is not None else (*reward_spec.shape, 1)
        # Unbounded: the new scheme's range differs from the env's (a Bounded env reward would fail is_in).
        reward_spec[out_key] = Unbounded(shape=shape, dtype=torch.float32, device=reward_spec.device)
        return reward_spec




class GuideDogReward(_EventReward):
    """The thesis's reward as a transform, so it can be swapped for another scheme without touching the env.

    It reads the *post-step* "geodesic_distance" (wall-aware, so a detour is not mistaken for progress) and the
    events, and calls ``scheme``, a :class:`~guidedog.envs.events.ThesisReward`: the one implementation of the
    thesis's reward, which the env's built-in reward calls too. ``step + collision * [collision] + fall * [fell]
    + goal * [reached_goal]``, the step penalty going from ``scheme.step_far`` at ``start_distance`` metres or
    more to ``scheme.step_near`` at the goal. The distance is read at float32 precision (``as_float32``); the
    result is cast to the reward's dtype.
    """

    def __init__(
        self,
        scheme: ThesisReward | None = None,
        *,
        start_distance: float,
        distance_key: NestedKey = "geodesic_distance",
        collision_key: NestedKey = "collision",
        fall_key: NestedKey = "fell",
        goal_key: NestedKey = "reached_goal",
        out_keys: NestedKey | Sequence[NestedKey] = ("reward",),
    ):
        super().__init__(distance_key, collision_key, fall_key, goal_key, out_keys)
        if scheme is not None and not isinstance(scheme, ThesisReward):
            raise TypeError(f"scheme must be a ThesisReward, got {type(scheme).__name__}")
        self.scheme = scheme if scheme is not None else ThesisReward()
        self.start_distance = check_distance("start_distance", start_distance)

    @classmethod
    def from_layout(cls, layout: Layout, scheme: ThesisReward | None = None, **kwargs) -> GuideDogReward:
        """The thesis scheme scaled to ``layout``: far = the start cell's geodesic distance to the goal."""
        kwargs.setdefault("start_distance", float(layout.geodesic_distance(layout.start_xy)))
        return cls(scheme, **kwargs)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        distance = self._distance(next_tensordict, "next tensordict")
        where = "next tensordict (the step's events)"
        events = {name: require(next_tensordict, key, self, where).detach().cpu().numpy()
                  for name, key in (("collision", self.collision_key), ("fell", self.fall_key),
                                    ("reached_goal", self.goal_key))}
        reward = self.scheme(events, distance.detach().cpu().numpy(), self.start_distance)
        return self._write(next_tensordict, torch.as_tensor(reward, device=distance.device))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.scheme}, start_distance={self.start_distance})"


class ProgressReward(_EventReward):
    """Potential-based progress shaping: ``k * (d_before - gamma * d_after) - step_cost`` plus event terms.

    ``d`` is the geodesic distance to the goal in metres ("geodesic_distance"; ``d_before`` from the
    pre-step tensordict, which right after a reset holds the reset observation's distance). The thesis's
    reward gives almost no signal about direction, so a learner wanders; here every cell gained towards the
    goal pays ``k * cell_size`` at once and every cell lost costs the same.

    Why this keeps the optimal policy: the shaping term is ``F(s, s') = gamma * Phi(s') - Phi(s)`` with the
    potential ``Phi(s) = -k * d(s)`` (Ng, Harada & Russell, 1999). Along any trajectory the discounted F terms
    telescope to ``gamma^T * Phi(s_T) - Phi(s_0)``; with ``Phi = 0`` at terminal states that is ``-Phi(s_0)``
    for every policy, so shaping cannot change which policy is best, only make it easier to find. That is
    exact with ``gamma`` = the learner's discount and ``zero_terminal_potential=True`` (the shaping of an
    episode then totals ``k * d_0`` however it ends; a fall refunds the distance still to go). The defaults
    (``gamma=1``, potential kept at terminal states) are the variant measured in DESIGN.md; they differ from
    the exact form by ``k * (d_0 - d_T)`` per terminated episode (a fall near the goal looks better than one
    far from it) and, for a discounting learner, by ``-(1 - gamma_learner) * k * d'`` per step (a small
    extra pull towards the goal). The terms that do change the optimum are meant to: the step cost (shorter
    is better) and the event weights.

    Defaults (to be tuned): ``k = 1`` per metre (a 0.5 m cell is worth 0.5, so a whole route of ~20 m is
    worth about 20); ``step_cost = 0.01`` per macro-step (a ~160-step route costs ~1.6, enough to prefer
    short routes and small next to progress); ``collision = -1`` (a bump costs about two cells of progress);
    ``fall = -5``; ``goal = +10`` (arrival clearly beats loitering near the goal). A non-finite distance
    change (a cell with no route to the goal) counts as no progress.
    """

    def __init__(
        self,
        k: float = 1.0,
        step_cost: float = 0.01,
        collision: float = -1.0,
        fall: float = -5.0,
        goal: float = 10.0,
        *,
        gamma: float = 1.0,
        zero_terminal_potential: bool = False,
        distance_key: NestedKey = "geodesic_distance",
        collision_key: NestedKey = "collision",
        fall_key: NestedKey = "fell",
        goal_key: NestedKey = "reached_goal",
        terminated_key: NestedKey = "terminated",
        out_keys: NestedKey | Sequence[NestedKey] = ("reward",),
    ):
        extra = (terminated_key,) if zero_terminal_potential else ()
        super().__init__(distance_key, collision_key, fall_key, goal_key, out_keys, extra_in_keys=extra)
        self.k = check_finite("k", k)
        self.step_cost = check_finite("step_cost", step_cost)
        self.collision = check_finite("collision", collision)
        self.fall = check_finite("fall", fall)
        self.goal = check_finite("goal", goal)
        self.gamma = check_finite("gamma", gamma)
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        self.zero_terminal_potential = bool(zero_terminal_potential)
        self.terminated_key = terminated_key

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        where = "pre-step tensordict (the env must also return it on reset)"
        d_before = self._distance(tensordict, where)
        d_after = self._distance(next_tensordict, "next tensordict")
        if self.zero_terminal_potential:
            terminated = require(next_tensordict, self.terminated_key, self, "next tensordict")
            d_after = torch.where(terminated.reshape(d_after.shape), torch.zeros_like(d_after), d_after)
        progress = d_before - self.gamma * d_after
        progress = torch.where(torch.isfinite(progress), progress, torch.zeros_like(progress))
        collision, fell, reached = self._events(next_tensordict)
        reward = self.k * progress - self.step_cost
        reward = reward + self.collision * collision + self.fall * fell + self.goal * reached
        return self._write(next_tensordict, reward)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(k={self.k}, step_cost={self.step_cost}, collision={self.collision}, "
            f"fall={self.fall}, goal={self.goal}, gamma={self.gamma}, "
            f"zero_terminal_potential={self.zero_terminal_potential})"
        )


class _AddedReward(Transform):
    """Shared plumbing of the terms added to a reward already there: the float64 sum and the offline ``forward``."""

    def _add(self, next_tensordict: TensorDictBase, extra: torch.Tensor) -> TensorDictBase:
        reward = require(next_tensordict, self.out_keys[0], self, "next tensordict")
        next_tensordict.set(self.out_keys[0], (reward.to(torch.float64) + extra.reshape(reward.shape)).to(reward.dtype))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline use: add the terms to stored transitions' rewards (``tensordict`` with a "next" entry)."""
        tensordict.set("next", self._step(tensordict, require(tensordict, "next", self, "transition tensordict")))
        return tensordict


class HandlerReward(_AddedReward):
    """Handler-aware terms added to the reward already in ``out_key`` (put it after the dog's reward
    transform): ``collision * [handler_collision] + clearance * max(0, margin - handler_clearance)
    + tension * harness_tension + near_miss * [near_miss] + arrival * [reached_goal] * [handler_at_goal]``
    (issue 16). Off unless given weights: every default is 0.

    Why these: team success needs zero handler collisions, which the dog's own reward never sees; the clearance
    term pays for room around the handler before it touches anything (a shaping signal the sparse collision
    lacks, per metre short of ``margin``); the tension term, per metre of harness stretch, for leaving the
    handler behind; the near-miss term, per macro a pedestrian passes within the near-miss distance of the
    handler, prices pedestrians alone (the clearance term prices walls as well, and most of the handler's
    collisions on ``dynamic`` are with pedestrians); the arrival term, on the macro the dog reaches the goal with
    its handler within reach of it (``handler_at_goal``), pays for the team arriving, which team success needs
    and the dog's goal reward does not see: a dog that reaches the goal with its handler strung out behind it
    scores success but not team success. Float64 maths, cast to the reward's dtype.
    """

    def __init__(self, collision: float = 0.0, clearance: float = 0.0, margin: float = 0.3, tension: float = 0.0,
                 near_miss: float = 0.0, arrival: float = 0.0, *, collision_key: NestedKey = "handler_collision",
                 clearance_key: NestedKey = "handler_clearance", tension_key: NestedKey = "harness_tension",
                 near_miss_key: NestedKey = "near_miss", goal_key: NestedKey = "reached_goal",
                 at_goal_key: NestedKey = "handler_at_goal", out_key: NestedKey = "reward"):
        self.arrival = check_finite("arrival", arrival)
        arrival_keys = [goal_key, at_goal_key] if self.arrival else []  # read only when the term is on
        super().__init__(in_keys=[collision_key, clearance_key, tension_key, near_miss_key, *arrival_keys],
                         out_keys=[out_key])
        self.collision = check_finite("collision", collision)
        self.clearance = check_finite("clearance", clearance)
        self.margin = check_distance("margin", margin)
        self.tension = check_finite("tension", tension)
        self.near_miss = check_finite("near_miss", near_miss)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        where = "next tensordict (the step's handler keys: is the handler on?)"
        values = [require(next_tensordict, key, self, where).to(torch.float64) for key in self.in_keys]
        collision, clearance, tension, near_miss = values[:4]
        extra = (self.collision * collision + self.clearance * torch.clamp(self.margin - clearance, min=0.0)
                 + self.tension * tension + self.near_miss * near_miss)
        if self.arrival:
            reached, at_goal = values[4:]
            extra = extra + self.arrival * reached.reshape(extra.shape) * at_goal.reshape(extra.shape)
        return self._add(next_tensordict, extra)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(collision={self.collision}, clearance={self.clearance}, "
                f"margin={self.margin}, tension={self.tension}, near_miss={self.near_miss}, "
                f"arrival={self.arrival})")


class ClearanceReward(_AddedReward):
    """``weight * max(0, margin - min(lidar))`` added to the reward already in ``out_key`` (put it after the
    dog's reward transform): a price on passing close to anything, paid per metre the post-step LiDAR minimum falls
    short of ``margin``, before a contact happens. Off unless given a weight (issue 19).

    Why: on ``dynamic`` most collisions are the dog brushing past a pedestrian that stopped for it; the collision
    penalty arrives only at contact, while the LiDAR minimum falls below ~0.25 m at every colliding macro and on
    few others, so a margin there prices the squeeze without pricing every wall. Float64 maths, cast to the
    reward's dtype.
    """

    def __init__(self, weight: float = 0.0, margin: float = 0.25, *, lidar_key: NestedKey = "lidar",
                 out_key: NestedKey = "reward"):
        super().__init__(in_keys=[lidar_key], out_keys=[out_key])
        self.weight = check_finite("weight", weight)
        self.margin = check_distance("margin", margin)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        lidar = require(next_tensordict, self.in_keys[0], self, "next tensordict (the post-step scan)")
        nearest = lidar.to(torch.float64).min(dim=-1).values
        return self._add(next_tensordict, self.weight * torch.clamp(self.margin - nearest, min=0.0))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(weight={self.weight}, margin={self.margin})"


class NoveltyReward(_AddedReward):
    """``weight / sqrt(count)`` added to the reward already in ``out_key``, ``count`` the macro-steps the robot has
    ended this episode in the square it stands in (:class:`~guidedog.envs.transforms.VisitMemory`'s
    "visit_count", put that transform before this one); nothing off the memory's grid. An episodic count-based
    exploration bonus (the count-based bonus of Strehl and Littman 2008, reset every episode as in Badia et al.
    2020's "Never give up"): a lost dog is paid for going where it has not been this episode, not for turning
    where it stands. Off unless given a weight (issue 15's ``map_free`` dog)."""

    def __init__(self, weight: float = 0.0, *, count_key: NestedKey = "visit_count", out_key: NestedKey = "reward"):
        super().__init__(in_keys=[count_key], out_keys=[out_key])
        self.weight = check_finite("weight", weight)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        count = require(next_tensordict, self.in_keys[0], self, "next tensordict (put VisitMemory before it)")
        count = count.to(torch.float64).reshape(next_tensordict.batch_size)
        return self._add(next_tensordict, torch.where(count > 0, self.weight / count.clamp(min=1).sqrt(),
                                                      torch.zeros_like(count)))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(weight={self.weight})"
