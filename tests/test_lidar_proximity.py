"""LidarProximity: the LiDAR's near field as its own input, 1 at the sensor, 0 from ``near`` metres on."""

import pytest
import torch
from ppo_world import ppo_rollout  # tests/ppo_world.py
from tensordict import TensorDict

from guidedog.envs.transforms import LidarProximity


def test_proximity_rises_linearly_inside_near_and_is_zero_beyond():
    td = LidarProximity(near=0.5)(TensorDict({"lidar": torch.tensor([[0.0, 0.1, 0.25, 0.5, 3.9]])}, [1]))
    torch.testing.assert_close(td["lidar_proximity"], torch.tensor([[1.0, 0.8, 0.5, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="near must be > 0"):
        LidarProximity(near=0.0)


def test_the_config_key_appends_the_near_field_of_the_rollouts_own_lidar():
    _, plain = ppo_rollout(3, lidar_proximity=0, visit_memory=3)
    env, td = ppo_rollout(3, lidar_proximity=1.0, visit_memory=3)
    beams = td["lidar"].shape[-1]
    assert td["observation"].shape[-1] == plain["observation"].shape[-1] + beams
    assert env.observation_spec["lidar_proximity"].shape == td["lidar"].shape[:1] + td["lidar"].shape[2:]
    expected = (1 - td["next", "lidar"]).clamp(0, 1).float()
    torch.testing.assert_close(td["next", "lidar_proximity"], expected)
    assert (expected > 0).any()  # the start room's walls are within 1 m: the channel is not all zeros
    # packed after the configured keys and before the visit-memory patch
    torch.testing.assert_close(td["next", "observation"][..., -beams - 9:-9], expected)
