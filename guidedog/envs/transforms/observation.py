"""The flat observation vector a network reads, built from named keys with fixed per-key scales."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded

from guidedog.envs.flat import DEFAULT_OBSERVATION_KEYS, pack_observation, resolve_scales
from guidedog.envs.lidar import LidarConfig
from guidedog.envs.transforms._common import DerivedObservation, require, require_spec

__all__ = ["FlatObservation"]


class FlatObservation(DerivedObservation):
    """``out_key`` = the float32 ``(*B, size)`` concatenation of ``key * scale`` for each of ``keys``, in order.

    ``keys`` default to the thesis's observation (:data:`~guidedog.envs.flat.DEFAULT_OBSERVATION_KEYS`: gps,
    heading, goal_vector, lidar, velocity, gyro, upright, collision); ``scales`` overrides the default scale of
    a key or gives one to a key the table lacks (:func:`~guidedog.envs.flat.observation_scales`; the LiDAR's is
    ``1 / lidar_range``). Bool keys count as 0 / 1. The input keys stay in the tensordict for the other
    transforms. The packing is :func:`guidedog.envs.flat.pack_observation`, the function the gymnasium adapter
    calls, so both give the same vector bit for bit (float64 products, one cast to float32).

    Why not TorchRL's ``CatTensors`` (+ a scaling transform per key): the vector must be the numpy adapter's
    bit for bit, and the products must be taken before the cast to float32; one transform that calls the shared
    function keeps one implementation and one transform call per step.

    Raises ``ValueError`` at construction for a key without a scale, ``KeyError`` naming a key missing from the
    env's spec or tensordict, and ``ValueError`` when the env's LiDAR range (its "lidar" spec's bound) is not
    ``lidar_range`` while the LiDAR scale is the default.
    """

    def __init__(
        self,
        keys: Sequence[str] = DEFAULT_OBSERVATION_KEYS,
        scales: Mapping[str, float] | None = None,
        out_key: NestedKey = "observation",
        *,
        lidar_range: float = LidarConfig().max_range,
    ):
        if isinstance(keys, str):
            keys = [keys]
        keys = list(keys)
        bad = [k for k in keys if not isinstance(k, str)]
        if bad:
            raise TypeError(f"FlatObservation keys must be str (top-level keys), got {bad}")
        self.scales = resolve_scales(keys, scales, max_range=lidar_range)
        super().__init__(in_keys=keys, out_keys=[out_key])
        self.keys = tuple(keys)
        self.lidar_range = float(lidar_range)
        self._default_lidar_scale = "lidar" in keys and "lidar" not in (scales or {})

    @property
    def out_key(self) -> NestedKey:
        return self.out_keys[0]

    def pack(self, tensordict: TensorDictBase, where: str = "tensordict") -> torch.Tensor:
        """The flat vector of ``tensordict``'s entries (any batch shape)."""
        values = {key: require(tensordict, key, self, where) for key in self.keys}
        device = next(iter(values.values())).device
        flat = pack_observation({k: v.detach().cpu().numpy() for k, v in values.items()}, self.keys, self.scales)
        return torch.from_numpy(flat).to(device)

    # ------------------------------------------------------------------ TorchRL hooks
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.out_key, self.pack(next_tensordict))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        size = 0
        for key in self.keys:
            require_spec(observation_spec, key, self)
            spec = observation_spec[key]
            feature_shape = spec.shape[len(batch):]
            if len(feature_shape) != 1:
                raise ValueError(f"FlatObservation packs keys with one feature dimension; {key!r} has shape "
                                 f"{tuple(spec.shape)} for batch {tuple(batch)}")
            size += int(feature_shape[0])
            if key == "lidar" and self._default_lidar_scale and isinstance(spec, Bounded):
                high = float(spec.space.high.max())
                if abs(high - self.lidar_range) > 1e-9 * max(high, 1.0):
                    raise ValueError(f"the env's LiDAR range is {high} m but FlatObservation scales it by "
                                     f"1/{self.lidar_range}: pass lidar_range={high}")
        observation_spec[self.out_key] = Unbounded(shape=(*batch, size), dtype=torch.float32,
                                                   device=observation_spec.device)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(keys={list(self.keys)}, out_key={self.out_key!r})"
