"""The guide-dog world: layouts, robot and gait, pedestrians, sensors, events and the dm_control task.

``guidedog.envs`` imports nothing from the rest of guidedog, and the dm_env / gymnasium world imports no torch:
the TorchRL pieces (the batched env and the transforms) load on first use.
"""

import importlib

import guidedog  # noqa: F401 - sets MUJOCO_GL for headless machines before mujoco is imported
from guidedog.envs.events import EVENT_KEYS, EventConfig, ThesisReward, detect_events
from guidedog.envs.flat import DEFAULT_OBSERVATION_KEYS, observation_scales, pack_observation
from guidedog.envs.gait import BASIC_MACROS, GaitConfig, Macro, control_tables
from guidedog.envs.gym import GuideDogGymEnv, register_envs
from guidedog.envs.handler import HandlerConfig
from guidedog.envs.layout import Layout, LayoutError, PedestrianRoute, builtin_names, resolve_layout
from guidedog.envs.lidar import LidarConfig
from guidedog.envs.oracle import RouteFollower
from guidedog.envs.robot import Quadruped
from guidedog.envs.simulator import BatchedSimulator, Randomisation, ResetDistribution
from guidedog.envs.task import Navigate, load
from guidedog.envs.world import World, WorldIndex

register_envs()

_LAZY = {  # torch-dependent pieces load on first use, so the dm_env world imports without torch
    "make_env": "guidedog.envs.batched", "GuideDogEnv": "guidedog.envs.batched",
    "RESET_PROBABILITY": "guidedog.envs.batched",
    "FlatObservation": "guidedog.envs.transforms", "GridDiscretisation": "guidedog.envs.transforms",
    "GuideDogReward": "guidedog.envs.transforms", "ProgressReward": "guidedog.envs.transforms",
    "HandlerReward": "guidedog.envs.transforms", "ClearanceReward": "guidedog.envs.transforms",
    "EpisodeStatistics": "guidedog.envs.transforms",
}


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'guidedog.envs' has no attribute {name!r}")


__all__ = [*_LAZY, "BASIC_MACROS", "BatchedSimulator", "DEFAULT_OBSERVATION_KEYS", "EVENT_KEYS", "GuideDogGymEnv",
    "Randomisation",
    "ResetDistribution", "register_envs",
    "EventConfig", "GaitConfig", "HandlerConfig", "Layout", "LayoutError", "LidarConfig", "Macro", "Navigate",
    "PedestrianRoute",
    "Quadruped", "RouteFollower", "ThesisReward", "World", "WorldIndex", "builtin_names", "control_tables",
    "detect_events", "load", "observation_scales", "pack_observation", "resolve_layout",
]
