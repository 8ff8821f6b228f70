"""TorchRL transforms for the guide-dog world: grid discretisation, the two reward schemes, episode statistics.

They read only TensorDict keys (no env internals), so they work on any env that provides "gps", "heading",
"geodesic_distance", "lidar" and the bool events "collision", "fell", "reached_goal", "timeout", batched
(``batch_size=[N]``) or not (``[]``). Everything is vectorised over the batch: no Python loop over robots.

Typical stacks::

    TransformedEnv(env, Compose(GridDiscretisation.from_layout(layout), ProgressReward(), EpisodeStatistics()))
    TransformedEnv(env, Compose(GuideDogReward.from_layout(layout), EpisodeStatistics()))

Reward transforms overwrite "reward" by default, so put :class:`EpisodeStatistics` after them for its
"return" to count the reward the learner sees.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

if TYPE_CHECKING:
    from guidedog.envs.layout import Layout

__all__ = ["EpisodeStatistics", "GridDiscretisation", "GuideDogReward", "ProgressReward"]


# ---------------------------------------------------------------------------------------------------- helpers
def _require(td: TensorDictBase, key: NestedKey, owner: Transform, where: str) -> torch.Tensor:
    """``td[key]``, or a KeyError that names the transform, the key and where it was looked for."""
    value = td.get(key, None)
    if value is None:
        present = sorted(str(k) for k in td.keys(include_nested=True, leaves_only=True))
        raise KeyError(
            f"{type(owner).__name__} needs the key {key!r} in the {where}, but it is missing "
            f"(present: {present}). Does the env provide it, or is the key configured differently?"
        )
    return value


def _as_keys(keys: NestedKey | Sequence[NestedKey]) -> list[NestedKey]:
    """TorchRL's convention: a str or a tuple is one (nested) key, a list is several."""
    return [keys] if isinstance(keys, str | tuple) else list(keys)


def _check_finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value}")
    return value


def _reset_mask(tensordict: TensorDictBase | None, reset_key: NestedKey, shape: torch.Size) -> torch.Tensor:
    """The sub-envs being reset as a bool ``shape`` (= batch + (1,)) mask; no "_reset" entry means all of them."""
    mask = None if tensordict is None else tensordict.get(reset_key, None)
    if mask is None:
        return torch.ones(shape, dtype=torch.bool)
    return mask.reshape(*shape[:-1], -1).any(-1, keepdim=True)


# ---------------------------------------------------------------------------------------------------- grid
class GridDiscretisation(Transform):
    """Position + heading -> grid cell, heading bin and one flat discrete state, for tabular Q-learning.

    Writes "cell" ``(*B, 2)`` int64 (row, col) with the convention of :meth:`Layout.world_to_cell` (x right =
    increasing column, y up = decreasing row, clipped to the grid), "heading_bin" ``(*B, 1)`` int64 (bin 0 is
    centred on heading 0 = +x, bins go counter-clockwise) and "state" ``(*B,)`` int64
    ``(row * cols + col) * heading_bins + heading_bin``, so a Q-table ``(num_states, num_actions)`` indexed by
    "state" gives ``(*B, num_actions)`` action values directly.

    "heading" is ``(cos yaw, sin yaw)``; a last dimension of 1 is read as the yaw angle in radians. A NaN
    position (a broken simulation, whose episode is ending anyway) maps to the arena centre rather than
    to an invalid index.
    """

    def __init__(
        self,
        shape: tuple[int, int] = (20, 20),
        cell_size: float = 0.5,
        heading_bins: int = 8,
        in_keys: Sequence[NestedKey] = ("gps", "heading"),
        out_keys: Sequence[NestedKey] = ("cell", "heading_bin", "state"),
    ):
        rows, cols = (int(v) for v in shape)
        if rows < 1 or cols < 1:
            raise ValueError(f"grid shape must be positive, got {shape}")
        if not cell_size > 0:
            raise ValueError(f"cell_size must be > 0, got {cell_size}")
        if int(heading_bins) != heading_bins or heading_bins < 1:
            raise ValueError(f"heading_bins must be a positive int, got {heading_bins!r}")
        # A sequence of keys (a tuple here is a sequence, not one nested key: the arity is fixed).
        in_keys = [in_keys] if isinstance(in_keys, str) else list(in_keys)
        out_keys = [out_keys] if isinstance(out_keys, str) else list(out_keys)
        if len(in_keys) != 2 or len(out_keys) != 3:
            raise ValueError(
                f"GridDiscretisation takes in_keys (position, heading) and out_keys (cell, heading_bin, state); "
                f"got {in_keys} and {out_keys}"
            )
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.shape = (rows, cols)
        self.cell_size = float(cell_size)
        self.heading_bins = int(heading_bins)

    @classmethod
    def from_layout(cls, layout: Layout, heading_bins: int = 8, subdivisions: int = 1, **kwargs) -> GridDiscretisation:
        """The grid of ``layout`` (its shape and cell size), each cell split ``subdivisions`` times per side (a finer
        state aliases less: fewer positions share a state whose best action differs)."""
        if int(subdivisions) != subdivisions or subdivisions < 1:
            raise ValueError(f"subdivisions must be a positive int, got {subdivisions!r}")
        rows, cols = layout.shape
        return cls(shape=(rows * subdivisions, cols * subdivisions), cell_size=layout.cell_size / subdivisions,
                   heading_bins=heading_bins, **kwargs)

    @property
    def num_states(self) -> int:
        """Number of discrete states: rows * cols * heading_bins (the Q-table's first dimension)."""
        return self.shape[0] * self.shape[1] * self.heading_bins

    # ------------------------------------------------------------------ maths
    def cell(self, xy: torch.Tensor) -> torch.Tensor:
        """World ``(..., 2)`` positions -> ``(..., 2)`` int64 (row, col), clipped to the grid."""
        rows, cols = self.shape
        xy = torch.nan_to_num(xy.to(torch.float64), nan=0.0)
        col = torch.floor((xy[..., 0] + cols * self.cell_size / 2) / self.cell_size).clamp(0, cols - 1)
        row = torch.floor((rows * self.cell_size / 2 - xy[..., 1]) / self.cell_size).clamp(0, rows - 1)
        return torch.stack([row, col], dim=-1).to(torch.int64)

    def heading_bin(self, heading: torch.Tensor) -> torch.Tensor:
        """``(..., 2)`` (cos, sin) or ``(..., 1)`` yaw -> ``(..., 1)`` int64 bin, bin 0 centred on +x."""
        heading = heading.to(torch.float64)
        if heading.shape[-1] == 2:
            yaw = torch.atan2(heading[..., 1:2], heading[..., 0:1])
        elif heading.shape[-1] == 1:
            yaw = heading
        else:
            raise ValueError(f"heading must be (..., 2) (cos, sin) or (..., 1) yaw, got shape {tuple(heading.shape)}")
        width = 2 * math.pi / self.heading_bins
        bins = torch.floor(torch.nan_to_num(yaw, nan=0.0) / width + 0.5)
        return torch.remainder(bins, self.heading_bins).to(torch.int64)

    def encode(self, cell: torch.Tensor, heading_bin: torch.Tensor) -> torch.Tensor:
        """(row, col) ``(..., 2)`` and bin ``(..., 1)`` -> flat state ``(...,)``."""
        return (cell[..., 0] * self.shape[1] + cell[..., 1]) * self.heading_bins + heading_bin[..., 0]

    def decode(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat state ``(...,)`` -> ((row, col) ``(..., 2)``, bin ``(..., 1)``), e.g. to draw a Q-table."""
        state = torch.as_tensor(state)
        heading_bin = torch.remainder(state, self.heading_bins)
        flat_cell = torch.div(state, self.heading_bins, rounding_mode="floor")
        cols = self.shape[1]
        cell = torch.stack([torch.div(flat_cell, cols, rounding_mode="floor"), torch.remainder(flat_cell, cols)], -1)
        return cell, heading_bin[..., None]

    # ------------------------------------------------------------------ TorchRL hooks
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        pos_key, heading_key = self.in_keys
        cell_key, bin_key, state_key = self.out_keys
        xy = _require(next_tensordict, pos_key, self, "tensordict")
        heading = _require(next_tensordict, heading_key, self, "tensordict")
        cell = self.cell(xy)
        heading_bin = self.heading_bin(heading)
        next_tensordict.set(cell_key, cell)
        next_tensordict.set(bin_key, heading_bin)
        next_tensordict.set(state_key, self.encode(cell, heading_bin))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # Transform._reset does not call _call: the reset observation needs its state too.
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline use (e.g. in a replay buffer): discretise the entries of ``tensordict`` itself."""
        return self._call(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.in_keys:
            if key not in observation_spec.keys(True, True):
                raise KeyError(
                    f"GridDiscretisation needs {key!r} in the observation spec; it has "
                    f"{sorted(str(k) for k in observation_spec.keys(True, True))}"
                )
        batch, device = observation_spec.shape, observation_spec.device
        rows, cols = self.shape
        cell_key, bin_key, state_key = self.out_keys
        observation_spec[cell_key] = Bounded(
            low=torch.zeros((*batch, 2), dtype=torch.int64),
            high=torch.tensor([rows - 1, cols - 1], dtype=torch.int64).expand(*batch, 2).clone(),
            shape=(*batch, 2),
            dtype=torch.int64,
            device=device,
        )
        observation_spec[bin_key] = Categorical(self.heading_bins, shape=(*batch, 1), dtype=torch.int64, device=device)
        observation_spec[state_key] = Categorical(self.num_states, shape=batch, dtype=torch.int64, device=device)
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(shape={self.shape}, cell_size={self.cell_size}, heading_bins={self.heading_bins}, "
            f"num_states={self.num_states})"
        )


# ---------------------------------------------------------------------------------------------------- rewards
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
        out_keys = _as_keys(out_keys)
        if len(out_keys) != 1:
            raise ValueError(f"{type(self).__name__} writes one reward key, got out_keys={out_keys}")
        super().__init__(in_keys=[distance_key, collision_key, fall_key, goal_key, *extra_in_keys], out_keys=out_keys)
        self.distance_key, self.collision_key, self.fall_key, self.goal_key = self.in_keys[:4]

    def _events(self, next_tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        where = "next tensordict (the step's events)"
        return tuple(
            _require(next_tensordict, key, self, where).to(torch.float64)
            for key in (self.collision_key, self.fall_key, self.goal_key)
        )

    def _write(self, next_tensordict: TensorDictBase, reward: torch.Tensor) -> TensorDictBase:
        out_key = self.out_keys[0]
        previous = next_tensordict.get(out_key, None)
        dtype = previous.dtype if previous is not None and previous.is_floating_point() else torch.float32
        next_tensordict.set(out_key, reward.to(dtype))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline use: recompute the reward of stored transitions (``tensordict`` with a "next" entry)."""
        next_tensordict = _require(tensordict, "next", self, "transition tensordict")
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

    ``reward = step + collision * [collision] + fall * [fell] + goal * [reached_goal]``, where the step
    penalty goes linearly from ``step_far`` at geodesic distance ``>= start_distance`` (metres) to
    ``step_near`` at the goal, read from the *post-step* "geodesic_distance" (wall-aware, so a detour is not
    mistaken for progress). A non-finite distance counts as far. Identical (float64 maths, then the reward's
    dtype) to :class:`guidedog.envs.events.ThesisReward`, the env's built-in reward.
    """

    def __init__(
        self,
        collision: float = -100.0,
        fall: float = -50.0,
        goal: float = 100.0,
        step_far: float = -10.0,
        step_near: float = -1.0,
        *,
        start_distance: float,
        distance_key: NestedKey = "geodesic_distance",
        collision_key: NestedKey = "collision",
        fall_key: NestedKey = "fell",
        goal_key: NestedKey = "reached_goal",
        out_keys: NestedKey | Sequence[NestedKey] = ("reward",),
    ):
        super().__init__(distance_key, collision_key, fall_key, goal_key, out_keys)
        self.collision = _check_finite("collision", collision)
        self.fall = _check_finite("fall", fall)
        self.goal = _check_finite("goal", goal)
        self.step_far = _check_finite("step_far", step_far)
        self.step_near = _check_finite("step_near", step_near)
        self.start_distance = _check_finite("start_distance", start_distance)
        if self.start_distance < 0:
            raise ValueError(f"start_distance must be >= 0 metres, got {start_distance}")

    @classmethod
    def from_layout(cls, layout: Layout, **kwargs) -> GuideDogReward:
        """The thesis scheme scaled to ``layout``: far = the start cell's geodesic distance to the goal."""
        kwargs.setdefault("start_distance", float(layout.geodesic_distance(layout.start_xy)))
        return cls(**kwargs)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        distance = _require(next_tensordict, self.distance_key, self, "next tensordict").to(torch.float64)
        collision, fell, reached = self._events(next_tensordict)
        # Same operations in the same order as ThesisReward.__call__, so the float32 results are bit-identical.
        frac = torch.clamp(distance / max(self.start_distance, 1e-9), 0.0, 1.0)
        frac = torch.where(torch.isfinite(frac), frac, torch.ones_like(frac))
        reward = self.step_near + (self.step_far - self.step_near) * frac
        reward = reward + self.collision * collision + self.fall * fell
        reward = reward + self.goal * reached
        return self._write(next_tensordict, reward)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(collision={self.collision}, fall={self.fall}, goal={self.goal}, "
            f"step_far={self.step_far}, step_near={self.step_near}, start_distance={self.start_distance})"
        )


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
        self.k = _check_finite("k", k)
        self.step_cost = _check_finite("step_cost", step_cost)
        self.collision = _check_finite("collision", collision)
        self.fall = _check_finite("fall", fall)
        self.goal = _check_finite("goal", goal)
        self.gamma = _check_finite("gamma", gamma)
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        self.zero_terminal_potential = bool(zero_terminal_potential)
        self.terminated_key = terminated_key

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        where = "pre-step tensordict (the env must also return it on reset)"
        d_before = _require(tensordict, self.distance_key, self, where).to(torch.float64)
        d_after = _require(next_tensordict, self.distance_key, self, "next tensordict").to(torch.float64)
        if self.zero_terminal_potential:
            terminated = _require(next_tensordict, self.terminated_key, self, "next tensordict")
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


# ---------------------------------------------------------------------------------------------------- statistics
class EpisodeStatistics(Transform):
    """Per-sub-env running statistics of the current episode, written into every step's output.

    Writes, float32 ``(*B, 1)``, under ``prefix`` ("episode"): "return" (sum of ``reward_key``: put this
    transform after a reward transform to count the shaped reward, before it to count the env's), "steps",
    "collisions" (count of collision steps), "fell" (count of falls; 0/1 when a fall ends the episode),
    "reached_goal" and "timed_out" (0/1), "path_length" (sum of |delta gps| in metres) and "min_clearance"
    (smallest LiDAR range seen in the episode, the reset observation included) and "start_distance" (the
    geodesic distance to the goal at the episode's start, from ``distance_key``; NaN if the env has none: what
    SPL needs when a curriculum starts episodes away from the fixed start). When ("next", "done") is
    True the ("next", "episode", ...) entries are the finished episode's totals, ready to log.

    Like TorchRL's RewardSum, the counters live in the tensordict (registered in the state spec) rather than
    in the transform, so partial resets, ``rollout``, collectors and batched envs need no hidden state:
    each step adds to the pre-step values, and ``_reset`` restarts only the sub-envs in the "_reset" mask.
    """

    STATS = ("return", "steps", "collisions", "fell", "reached_goal", "timed_out", "path_length", "min_clearance",
             "start_distance")

    def __init__(
        self,
        prefix: str = "episode",
        *,
        reward_key: NestedKey = "reward",
        gps_key: NestedKey = "gps",
        lidar_key: NestedKey = "lidar",
        collision_key: NestedKey = "collision",
        fall_key: NestedKey = "fell",
        goal_key: NestedKey = "reached_goal",
        timeout_key: NestedKey = "timeout",
        distance_key: NestedKey | None = "geodesic_distance",
        reset_key: NestedKey = "_reset",
    ):
        if not isinstance(prefix, str) or not prefix:
            raise ValueError(f"prefix must be a non-empty str, got {prefix!r}")
        super().__init__(
            in_keys=[reward_key, gps_key, lidar_key, collision_key, fall_key, goal_key, timeout_key],
            out_keys=[(prefix, name) for name in self.STATS],
        )
        self.prefix = prefix
        self.reward_key, self.gps_key, self.lidar_key = self.in_keys[:3]
        self.collision_key, self.fall_key, self.goal_key, self.timeout_key = self.in_keys[3:]
        self.reset_key = reset_key
        self.distance_key = distance_key

    def _initial(self, tensordict_reset: TensorDictBase, shape: torch.Size) -> dict[str, torch.Tensor]:
        lidar = _require(tensordict_reset, self.lidar_key, self, "reset tensordict")
        values = {name: torch.zeros(shape, dtype=torch.float32, device=lidar.device) for name in self.STATS}
        values["min_clearance"] = lidar.min(dim=-1, keepdim=True).values.to(torch.float32).reshape(shape)
        distance = None if self.distance_key is None else tensordict_reset.get(self.distance_key, None)
        values["start_distance"] = (torch.full(shape, math.nan, device=lidar.device) if distance is None
                                    else distance.reshape(shape).to(torch.float32))
        return values

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        shape = torch.Size((*tensordict_reset.batch_size, 1))
        fresh = self._initial(tensordict_reset, shape)
        mask = _reset_mask(tensordict, self.reset_key, shape).to(fresh["steps"].device)
        for name, value in fresh.items():
            previous = None if tensordict is None else tensordict.get((self.prefix, name), None)
            if previous is not None:
                value = torch.where(mask, value, previous.reshape(shape))
            tensordict_reset.set((self.prefix, name), value)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        nxt = "next tensordict"
        shape = torch.Size((*next_tensordict.batch_size, 1))

        def flag(key):
            return _require(next_tensordict, key, self, nxt).reshape(shape).to(torch.float32)

        reward = _require(next_tensordict, self.reward_key, self, nxt).reshape(shape).to(torch.float32)
        gps_after = _require(next_tensordict, self.gps_key, self, nxt)
        gps_before = _require(tensordict, self.gps_key, self, "pre-step tensordict")
        lidar = _require(next_tensordict, self.lidar_key, self, nxt)
        step_length = torch.linalg.vector_norm((gps_after - gps_before).to(torch.float32), dim=-1, keepdim=True)
        step_length = torch.where(torch.isfinite(step_length), step_length, torch.zeros_like(step_length))
        clearance = lidar.min(dim=-1, keepdim=True).values.to(torch.float32).reshape(shape)

        def previous(name, default):
            value = tensordict.get((self.prefix, name), None)
            if value is None:  # a step without prior counters (no reset through this transform): a fresh episode
                return torch.full(shape, default, dtype=torch.float32, device=reward.device)
            return value.reshape(shape)

        updates = {
            "return": previous("return", 0.0) + reward,
            "steps": previous("steps", 0.0) + 1.0,
            "collisions": previous("collisions", 0.0) + flag(self.collision_key),
            "fell": previous("fell", 0.0) + flag(self.fall_key),
            "reached_goal": torch.maximum(previous("reached_goal", 0.0), flag(self.goal_key)),
            "timed_out": torch.maximum(previous("timed_out", 0.0), flag(self.timeout_key)),
            "path_length": previous("path_length", 0.0) + step_length.reshape(shape),
            "min_clearance": torch.minimum(previous("min_clearance", math.inf), clearance),
            "start_distance": previous("start_distance", math.nan),
        }
        for name, value in updates.items():
            next_tensordict.set((self.prefix, name), value)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            "EpisodeStatistics accumulates along an episode inside env.step/reset; it cannot be applied to "
            "stored, shuffled data. Read the ('next', 'episode', ...) entries of the collected batch instead."
        )

    def _stat_specs(self, batch: torch.Size, device) -> Composite:
        return Composite(
            {name: Unbounded(shape=(*batch, 1), dtype=torch.float32, device=device) for name in self.STATS},
            shape=batch,
            device=device,
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.prefix] = self._stat_specs(observation_spec.shape, observation_spec.device)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        # Registered as state too (the RewardSum pattern), so reset and batched envs carry the counters.
        state_spec = input_spec.get("full_state_spec", None)
        if state_spec is None:
            state_spec = Composite(shape=input_spec.shape, device=input_spec.device)
        state_spec[self.prefix] = self._stat_specs(input_spec.shape, input_spec.device)
        input_spec["full_state_spec"] = state_spec
        return input_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(prefix={self.prefix!r}, reward_key={self.reward_key!r})"
