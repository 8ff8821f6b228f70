"""TorchRL transforms for the guide-dog world, one concept per module: the flat observation (observation), the
grid state (grid), the two reward schemes (rewards), episode statistics (statistics), a memory of the places
visited (memory) and of the macros chosen last (recent_actions), the LiDAR's near field (proximity).

They read only TensorDict keys (no env internals), so they work on any env that provides the keys they name
("gps", "heading", "geodesic_distance", "lidar", the bool events "collision", "fell", "reached_goal",
"timed_out", ...), batched (``batch_size=[N]``) or not (``[]``). Everything is vectorised over the batch: no
Python loop over robots.

Typical stacks::

    TransformedEnv(env, Compose(FlatObservation(), GridDiscretisation.from_layout(layout), ProgressReward(),
                                EpisodeStatistics()))
    TransformedEnv(env, Compose(FlatObservation(), GuideDogReward.from_layout(layout), EpisodeStatistics()))

Reward transforms overwrite "reward" by default, so put :class:`EpisodeStatistics` after them for its
"return" to count the reward the learner sees.
"""

from guidedog.envs.transforms.grid import GridDiscretisation
from guidedog.envs.transforms.memory import VisitMemory
from guidedog.envs.transforms.observation import FlatObservation
from guidedog.envs.transforms.proximity import LidarProximity
from guidedog.envs.transforms.recent_actions import RecentActions
from guidedog.envs.transforms.rewards import (
    ClearanceReward,
    GuideDogReward,
    HandlerReward,
    NoveltyReward,
    ProgressReward,
)
from guidedog.envs.transforms.statistics import EpisodeStatistics

__all__ = ["ClearanceReward", "EpisodeStatistics", "FlatObservation", "GridDiscretisation", "GuideDogReward",
           "HandlerReward", "LidarProximity", "NoveltyReward", "ProgressReward", "RecentActions", "VisitMemory"]
