"""Helpers the guide-dog transforms share: key lookup with clear errors, key lists, reset masks, state specs,
precision."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite
from torchrl.envs.transforms import Transform


def require(td: TensorDictBase, key: NestedKey, owner: Transform, where: str) -> torch.Tensor:
    """``td[key]``, or a KeyError that names the transform, the key and where it was looked for."""
    value = td.get(key, None)
    if value is None:
        present = sorted(str(k) for k in td.keys(include_nested=True, leaves_only=True))
        raise KeyError(
            f"{type(owner).__name__} needs the key {key!r} in the {where}, but it is missing "
            f"(present: {present}). Does the env provide it, or is the key configured differently?"
        )
    return value


def require_spec(observation_spec: Composite, key: NestedKey, owner: Transform) -> None:
    """A KeyError that names the transform, the key and the keys the observation spec has, if ``key`` is not one."""
    present = observation_spec.keys(True, True)
    if key not in present:
        raise KeyError(f"{type(owner).__name__} needs {key!r} in the observation spec; it has "
                       f"{sorted(str(k) for k in present)}")


def as_keys(keys: NestedKey | Sequence[NestedKey]) -> list[NestedKey]:
    """TorchRL's convention: a str or a tuple is one (nested) key, a list is several."""
    return [keys] if isinstance(keys, str | tuple) else list(keys)


def check_finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value}")
    return value


def check_distance(name: str, value: float) -> float:
    """A finite distance in metres, >= 0 (margins, ranges, start distances)."""
    value = check_finite(name, value)
    if value < 0:
        raise ValueError(f"{name} must be >= 0 metres, got {value}")
    return value


def reset_mask(tensordict: TensorDictBase | None, reset_key: NestedKey, shape: torch.Size) -> torch.Tensor:
    """The sub-envs being reset as a bool ``shape`` (= batch + (1,)) mask; no "_reset" entry means all of them."""
    mask = None if tensordict is None else tensordict.get(reset_key, None)
    if mask is None:
        return torch.ones(shape, dtype=torch.bool)
    return mask.reshape(*shape[:-1], -1).any(-1, keepdim=True)


def register_state(input_spec: Composite, specs: dict) -> Composite:
    """``input_spec`` with ``specs`` added to its "full_state_spec" (made if missing): a transform whose output
    is also its state across steps registers it so (the RewardSum pattern), and reset, batched envs and collectors
    carry it."""
    state_spec = input_spec.get("full_state_spec", None)
    if state_spec is None:
        state_spec = Composite(shape=input_spec.shape, device=input_spec.device)
    for key, spec in specs.items():
        state_spec[key] = spec
    input_spec["full_state_spec"] = state_spec
    return input_spec


def as_float32(value: torch.Tensor) -> torch.Tensor:
    """A float input read at float32 precision (ints and bools pass unchanged).

    The env emits its keys at the world's float64 precision; the grid, reward and statistics transforms were
    measured (docs/results.md) on float32 keys, so they round their float inputs to float32 first and every cell,
    reward and record stays bit for bit what it was. Their own maths is unchanged (float64 where it was).
    """
    return value.to(torch.float32) if value.is_floating_point() else value


class DerivedObservation(Transform):
    """A transform that writes new observation keys computed from others (``_call``), at every step, at reset
    (``Transform._reset`` does not call ``_call``) and offline on stored data (``forward``)."""

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)
