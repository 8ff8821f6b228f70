"""The LiDAR's near field, magnified: how close each beam's obstacle is within ``near`` metres.

Why: the flat observation scales every range by ``1 / max_range`` (4 m), so the last few centimetres before a
wall, the ones that decide a collision, move an input by about 0.01. A held-out ``map_free`` dog's first contacts
are mostly FORWARD and the arcs grazing a wall (issue 15, docs/generalisation.md). Proximity, ``1 - range / near``
clipped to [0, 1], reads 0 beyond ``near`` and rises to 1 at the sensor, ``max_range / near`` times as steep as the
range input: the near field gets its own, well-resolved channel, as nearness (inverse depth) is given to
navigation networks, while the ranges stay in the observation for what lies farther.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite

from guidedog.envs.transforms._common import DerivedObservation, check_finite, require, require_spec


class LidarProximity(DerivedObservation):
    """``out_key`` = ``clip(1 - in_key / near, 0, 1)`` per beam (``(*B, num_beams)`` float32; 1 at the sensor, 0 at
    ``near`` metres and beyond). Stateless: computed at every step and reset from the ``in_key`` ranges."""

    def __init__(self, near: float = 1.0, *, in_key: NestedKey = "lidar", out_key: NestedKey = "lidar_proximity"):
        near = check_finite("near", near)
        if near <= 0:
            raise ValueError(f"near must be > 0 metres, got {near}")
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.near, self.in_key, self.out_key = near, in_key, out_key

    def proximity(self, ranges: torch.Tensor) -> torch.Tensor:
        return (1.0 - ranges.to(torch.float32) / self.near).clamp(0.0, 1.0)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.out_key, self.proximity(require(next_tensordict, self.in_key, self, "tensordict")))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        require_spec(observation_spec, self.in_key, self)
        spec = observation_spec[self.in_key]
        observation_spec[self.out_key] = Bounded(0.0, 1.0, shape=spec.shape, dtype=torch.float32,
                                                 device=observation_spec.device)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(near={self.near}, in_key={self.in_key!r}, out_key={self.out_key!r})"
