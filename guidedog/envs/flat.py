"""The flat observation vector a network reads: one key list, one scale table, one packing function.

The world emits named keys only (``"gps"``, ``"lidar"``, ...). The flat, scaled float32 vector is built from a
list of those keys by :func:`pack_observation`, the one implementation that both the TorchRL transform
(:class:`~guidedog.envs.transforms.FlatObservation`) and the gymnasium adapter call. Numpy only, so the
dm_env / gymnasium world imports no torch.

Each key is multiplied by a fixed scale so every entry is roughly of unit range and no running normaliser is
needed; the maths is float64 (the world's precision) and the result is cast to float32 once, so the default
keys give bit for bit the vector the env packed itself before the keys were split out.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from guidedog.envs.lidar import LidarConfig

# The observation of the thesis's experiment (the order of the flat vector): position, heading, goal direction,
# LiDAR, body state and the "collided last step" bit (without it a blocked step returns the same observation).
DEFAULT_OBSERVATION_KEYS = ("gps", "heading", "goal_vector", "lidar", "velocity", "gyro", "upright", "collision")
# Observation modes of issue 15 (config key observation_mode): "gps" is the thesis's; "map_free" has no absolute
# position (LiDAR, egocentric goal vector, body state, collision bit); "route_hint" adds the direction to a point
# ~1 m down the geodesic route, as a guide dog that knows the building's floor plan would have.
OBSERVATION_MODES = {
    "gps": DEFAULT_OBSERVATION_KEYS,
    "map_free": ("goal_vector", "lidar", "velocity", "gyro", "upright", "collision"),
    "route_hint": ("route_hint", "goal_vector", "lidar", "velocity", "gyro", "upright", "collision"),
}
# What a policy reads of its handler (issue 16), appended to any mode's keys when the handler is on (so every
# observation without one keeps its size): where the handler is and how it moves (the dog's frame), the harness
# tension, and the "handler collided last step" bit.
HANDLER_OBSERVATION_KEYS = ("handler_position", "handler_velocity", "harness_tension", "handler_collision")


def observation_scales(max_range: float = LidarConfig().max_range) -> dict[str, float]:
    """The default scale of every key the flat vector may hold; ``max_range`` is the LiDAR's range cap (metres).

    gps: metres, the arena spans [-5, 5] (in a fixed maze the policy needs to know where it is); goal_vector:
    metres, up to ~14 across the arena; lidar: metres up to the range cap; velocity: m/s (the trot walks at
    ~0.3); gyro: rad/s; heading (cos, sin), upright and the bool collision bit are already in [-1, 1]. Keys
    outside the thesis's observation: accelerometer (m/s^2, gravity ~ 1 after scaling) and geodesic_distance
    (metres along the grid; privileged, it needs the maze's map); route_hint (a unit vector in the robot's frame,
    from the maze's map); the handler's keys (metres, m/s, metres of stretch, bools: all of order 1); visit_memory
    (the VisitMemory transform's counts, already in [0, 1]); recent_actions (RecentActions' one-hot macros);
    lidar_proximity (LidarProximity's near field, in [0, 1]).
    """
    if not max_range > 0:
        raise ValueError(f"max_range must be > 0, got {max_range}")
    return {
        "gps": 1 / 5.0,
        "heading": 1.0,
        "goal_vector": 1 / 10.0,
        "lidar": 1 / max_range,
        "velocity": 1 / 0.5,
        "gyro": 1 / 5.0,
        "upright": 1.0,
        "collision": 1.0,
        "accelerometer": 1 / 10.0,
        "geodesic_distance": 1 / 10.0,
        "route_hint": 1.0,
        "handler_position": 1.0,
        "handler_velocity": 1.0,
        "harness_tension": 1.0,
        "handler_collision": 1.0,
        "handler_clearance": 1.0,
        "near_miss": 1.0,
        "visit_memory": 1.0,
        "recent_actions": 1.0,
        "lidar_proximity": 1.0,
    }


def resolve_scales(keys: Sequence[str], scales: Mapping[str, float] | None = None,
                   max_range: float = LidarConfig().max_range) -> tuple[float, ...]:
    """The scale of each of ``keys``: ``scales[key]`` if given, else the default table's.

    Raises ``ValueError`` naming a key that has no scale, a repeated key or an empty key list.
    """
    keys = list(keys)
    if not keys:
        raise ValueError("the flat observation needs at least one key")
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        raise ValueError(f"observation keys repeat {repeated}: {keys}")
    table = {**observation_scales(max_range), **(scales or {})}
    unknown = [k for k in keys if k not in table]
    if unknown:
        raise ValueError(f"no scale for observation key(s) {unknown}; keys with a default scale: {sorted(table)} "
                         "(pass scales={key: factor} for another key)")
    out = []
    for k in keys:
        value = float(table[k])
        if not np.isfinite(value):
            raise ValueError(f"the scale of observation key {k!r} must be finite, got {value}")
        out.append(value)
    return tuple(out)


def pack_observation(values: Mapping[str, np.ndarray], keys: Sequence[str], scales: Sequence[float]) -> np.ndarray:
    """The ``(..., size)`` float32 concatenation of ``values[key] * scale`` along the last axis, in ``keys`` order.

    ``values`` maps each key to an array whose last axis holds that key's entries (bool keys count as 0 / 1).
    Every product is computed in the array's precision (float64 for the world's values) before one cast to
    float32.
    """
    missing = [k for k in keys if k not in values]
    if missing:
        raise KeyError(f"the flat observation needs the key(s) {missing}, but they are missing "
                       f"(present: {sorted(values)})")
    parts = [np.asarray(values[k]) * scale for k, scale in zip(keys, scales)]
    return np.concatenate(parts, axis=-1, dtype=np.float32)


__all__ = ["DEFAULT_OBSERVATION_KEYS", "HANDLER_OBSERVATION_KEYS", "OBSERVATION_MODES", "observation_scales",
           "pack_observation", "resolve_scales"]
