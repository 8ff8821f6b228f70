"""VisitMemory: the episode's visit counts around the dog, in its own frame, restarted per sub-env at resets."""

import pytest
import torch
from ppo_world import ppo_rollout  # tests/ppo_world.py
from tensordict import TensorDict

from guidedog.algorithms import get_algorithm
from guidedog.config import ConfigError
from guidedog.envs.transforms import VisitMemory

EAST, WEST = [1.0, 0.0], [-1.0, 0.0]


def state(xy, heading):
    return TensorDict({"gps": torch.tensor(xy, dtype=torch.float64), "heading": torch.tensor(heading)},
                      batch_size=[len(xy)])


def grid(td, k=3):
    return td["visit_memory"].reshape(-1, k, k)  # row 0 ahead, column 0 left


def test_the_cells_walked_lie_behind_and_come_ahead_when_the_dog_turns_round():
    memory = VisitMemory(patch=3, cell=0.5, size=8, cap=4)
    start = memory._reset(None, state([[0.1, 0.1]], [EAST]))
    assert start["visit_counts"].sum() == 1 and grid(start)[0, 1, 1] == 0.25  # the start cell, once
    walked = memory._step(start, state([[0.6, 0.1]], [EAST]))  # one cell east, facing east
    assert grid(walked)[0, 2, 1] == 0.25 and grid(walked)[0, 0, 1] == 0  # the start behind, nothing ahead
    turned = memory._step(walked, state([[0.6, 0.1]], [WEST]))  # the same cell, facing back west
    assert grid(turned)[0, 0, 1] == 0.25  # the start cell is now ahead
    assert grid(turned)[0, 1, 1] == 0.5  # and the cell it stands in was counted twice
    north = memory._step(turned, state([[0.6, 0.6]], [EAST]))  # a cell north, facing east: the walk on its right
    assert grid(north)[0, 1, 2] == 0.5 and grid(north)[0, 2, 2] == 0.25 and grid(north)[0, 1, 0] == 0


def test_a_partial_reset_restarts_only_its_sub_env():
    memory = VisitMemory(patch=3, cell=0.5, size=8)
    td = memory._reset(None, state([[0.1, 0.1], [0.1, 0.1]], [EAST, EAST]))
    td = memory._step(td, state([[0.6, 0.1], [0.6, 0.1]], [EAST, EAST]))
    td["_reset"] = torch.tensor([[False], [True]])
    fresh = memory._reset(td, state([[0.6, 0.1], [2.0, 2.0]], [EAST, EAST]))
    assert fresh["visit_counts"].sum(-1).tolist() == [2, 1]
    torch.testing.assert_close(fresh["visit_origin"], torch.tensor([[0.1, 0.1], [2.0, 2.0]]))  # its own start


def test_off_the_grid_reads_as_unvisited_and_counts_nothing():
    memory = VisitMemory(patch=3, cell=0.5, size=4)
    td = memory._reset(None, state([[0.0, 0.0]], [EAST]))
    td = memory._step(td, state([[5.0, 0.0]], [EAST]))
    assert td["visit_counts"].sum() == 1 and td["visit_memory"].sum() == 0


def test_the_config_key_appends_the_patch_to_the_observation_in_the_batched_world():
    _, plain = ppo_rollout(3, visit_memory=0)
    _, td = ppo_rollout(3, visit_memory=5)
    assert td["observation"].shape[-1] == plain["observation"].shape[-1] + 25
    torch.testing.assert_close(td["observation"][..., -25:], td["visit_memory"])
    # the reset and each step count once, per sub-env
    assert td["next", "visit_counts"].sum(-1).tolist() == [[2, 3, 4], [2, 3, 4]]
    with pytest.raises(ConfigError, match="'visit_memory'.*odd"):
        get_algorithm("ppo").default_config(visit_memory=4)


def test_the_novelty_bonus_pays_less_for_each_return_to_a_square():
    from guidedog.envs.transforms import NoveltyReward

    bonus = NoveltyReward(0.5)
    td = TensorDict({"reward": torch.zeros(3, 1), "visit_count": torch.tensor([[1.0], [4.0], [0.0]])}, [3])
    out = bonus._step(TensorDict({}, [3]), td)
    torch.testing.assert_close(out["reward"], torch.tensor([[0.5], [0.25], [0.0]]))  # off the grid: nothing


def test_the_config_key_adds_the_bonus_to_the_worlds_reward():
    rewards = []
    for weight in (0.0, 0.5):
        torch.manual_seed(0)  # the same random macros in both worlds
        _, td = ppo_rollout(3, novelty_reward=weight)
        rewards.append(td["next", "reward"])
        if weight:
            count = td["next", "visit_count"]
            assert td["observation"].shape[-1] == 46  # no patch in the observation: the bonus alone
    torch.testing.assert_close(rewards[1] - rewards[0], 0.5 / count.sqrt())
