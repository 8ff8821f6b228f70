"""Per-sub-env statistics of the current episode (return, steps, collisions, path length, ...), as state."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from guidedog.envs.transforms._common import as_float32, register_state, require, reset_mask

__all__ = ["EpisodeStatistics"]


class EpisodeStatistics(Transform):
    """Per-sub-env running statistics of the current episode, written into every step's output.

    Writes, float32 ``(*B, 1)``, under ``prefix`` ("episode"): "return" (sum of ``reward_key``: put this
    transform after a reward transform to count the shaped reward, before it to count the env's), "steps",
    "collisions" (count of collision steps), "fell" (count of falls; 0/1 when a fall ends the episode),
    "reached_goal", "timed_out" and "diverged" (0/1; "diverged" from ``diverged_key`` when the env has it: the
    physics broke down and the episode was ended), "path_length" (sum of |delta gps| in metres) and "min_clearance"
    (smallest LiDAR range seen in the episode, the reset observation included) and "start_distance" (the
    geodesic distance to the goal at the episode's start, from ``distance_key``; NaN if the env has none: what
    SPL needs when a curriculum starts episodes away from the fixed start). When ("next", "done") is
    True the ("next", "episode", ...) entries are the finished episode's totals, ready to log. "timed_out" reads
    the env's event of the same name (``timed_out_key``). Float inputs are read at float32 precision.

    With ``handler=True`` (a world with the handler, issue 16) also: "handler_collisions" and "near_misses"
    (counts of steps with the handler's events), "handler_min_clearance" (its smallest clearance, m),
    "handler_path_length" and "handler_turning" (the metres it walked and its absolute heading change, radians:
    smoothness is their ratio), "peak_tension" (the harness's largest stretch, m) and "team_arrived" (0/1: at
    the step the dog reached the goal, the handler was near it too); team success is ``reached_goal and
    team_arrived and handler_collisions == 0``.

    Like TorchRL's RewardSum, the counters live in the tensordict (registered in the state spec) rather than
    in the transform, so partial resets, ``rollout``, collectors and batched envs need no hidden state:
    each step adds to the pre-step values, and ``_reset`` restarts only the sub-envs in the "_reset" mask.
    """

    STATS = ("return", "steps", "collisions", "fell", "reached_goal", "timed_out", "diverged", "path_length",
             "min_clearance",
             "start_distance")
    HANDLER_STATS = ("handler_collisions", "near_misses", "handler_min_clearance", "handler_path_length",
                     "handler_turning", "peak_tension", "team_arrived")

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
        timed_out_key: NestedKey = "timed_out",
        diverged_key: NestedKey = "diverged",
        distance_key: NestedKey | None = "geodesic_distance",
        reset_key: NestedKey = "_reset",
        handler: bool = False,
    ):
        if not isinstance(prefix, str) or not prefix:
            raise ValueError(f"prefix must be a non-empty str, got {prefix!r}")
        self.stats = self.STATS + (self.HANDLER_STATS if handler else ())
        super().__init__(
            in_keys=[reward_key, gps_key, lidar_key, collision_key, fall_key, goal_key, timed_out_key],
            out_keys=[(prefix, name) for name in self.stats],
        )
        self.handler = bool(handler)
        self.prefix = prefix
        self.reward_key, self.gps_key, self.lidar_key = self.in_keys[:3]
        self.collision_key, self.fall_key, self.goal_key, self.timed_out_key = self.in_keys[3:]
        self.reset_key = reset_key
        self.diverged_key = diverged_key
        self.distance_key = distance_key

    def _initial(self, tensordict_reset: TensorDictBase, shape: torch.Size) -> dict[str, torch.Tensor]:
        lidar = require(tensordict_reset, self.lidar_key, self, "reset tensordict")
        values = {name: torch.zeros(shape, dtype=torch.float32, device=lidar.device) for name in self.stats}
        values["min_clearance"] = lidar.min(dim=-1, keepdim=True).values.to(torch.float32).reshape(shape)
        if self.handler:
            for name, key in (("handler_min_clearance", "handler_clearance"), ("peak_tension", "harness_tension")):
                values[name] = as_float32(require(tensordict_reset, key, self, "reset tensordict")).reshape(shape)
        distance = None if self.distance_key is None else tensordict_reset.get(self.distance_key, None)
        values["start_distance"] = (torch.full(shape, math.nan, device=lidar.device) if distance is None
                                    else distance.reshape(shape).to(torch.float32))
        return values

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        shape = torch.Size((*tensordict_reset.batch_size, 1))
        fresh = self._initial(tensordict_reset, shape)
        mask = reset_mask(tensordict, self.reset_key, shape).to(fresh["steps"].device)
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
            return require(next_tensordict, key, self, nxt).reshape(shape).to(torch.float32)

        reward = require(next_tensordict, self.reward_key, self, nxt).reshape(shape).to(torch.float32)
        gps_after = require(next_tensordict, self.gps_key, self, nxt)
        gps_before = require(tensordict, self.gps_key, self, "pre-step tensordict")
        lidar = require(next_tensordict, self.lidar_key, self, nxt)
        step_length = torch.linalg.vector_norm(as_float32(gps_after) - as_float32(gps_before), dim=-1, keepdim=True)
        step_length = torch.where(torch.isfinite(step_length), step_length, torch.zeros_like(step_length))
        clearance = lidar.min(dim=-1, keepdim=True).values.to(torch.float32).reshape(shape)

        diverged = next_tensordict.get(self.diverged_key, None)  # optional: envs without the event never diverge
        diverged = (torch.zeros(shape, dtype=torch.float32, device=reward.device) if diverged is None
                    else diverged.reshape(shape).to(torch.float32))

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
            "timed_out": torch.maximum(previous("timed_out", 0.0), flag(self.timed_out_key)),
            "diverged": torch.maximum(previous("diverged", 0.0), diverged),
            "path_length": previous("path_length", 0.0) + step_length.reshape(shape),
            "min_clearance": torch.minimum(previous("min_clearance", math.inf), clearance),
            "start_distance": previous("start_distance", math.nan),
        }
        if self.handler:
            def value(key):
                return as_float32(require(next_tensordict, key, self, nxt)).reshape(shape).to(torch.float32)

            updates.update({
                "handler_collisions": previous("handler_collisions", 0.0) + flag("handler_collision"),
                "near_misses": previous("near_misses", 0.0) + flag("near_miss"),
                "handler_min_clearance": torch.minimum(previous("handler_min_clearance", math.inf),
                                                       value("handler_clearance")),
                "handler_path_length": previous("handler_path_length", 0.0) + value("handler_step"),
                "handler_turning": previous("handler_turning", 0.0) + value("handler_turn"),
                "peak_tension": torch.maximum(previous("peak_tension", 0.0), value("harness_tension")),
                "team_arrived": torch.maximum(previous("team_arrived", 0.0),
                                              flag(self.goal_key) * flag("handler_at_goal")),
            })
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
            {name: Unbounded(shape=(*batch, 1), dtype=torch.float32, device=device) for name in self.stats},
            shape=batch,
            device=device,
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.prefix] = self._stat_specs(observation_spec.shape, observation_spec.device)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        # Registered as state too (the RewardSum pattern), so reset and batched envs carry the counters.
        return register_state(input_spec, {self.prefix: self._stat_specs(input_spec.shape, input_spec.device)})

    def __repr__(self) -> str:
        handler = ", handler=True" if self.handler else ""
        return f"{type(self).__name__}(prefix={self.prefix!r}, reward_key={self.reward_key!r}{handler})"
