"""RecentActions: the last macros as one-hot vectors, newest first, zero at every episode start (per sub-env)."""

import pytest
import torch
from ppo_world import ppo_rollout  # tests/ppo_world.py
from tensordict import TensorDict

from guidedog.envs.transforms import RecentActions


def test_a_step_pushes_the_macro_in_front_and_drops_the_oldest():
    memory = RecentActions(steps=2, num_actions=3)
    td = memory._reset(None, TensorDict({}, [2]))
    assert td["recent_actions"].shape == (2, 6) and td["recent_actions"].sum() == 0
    td["action"] = torch.tensor([2, 0])
    first = memory._step(td, TensorDict({}, [2]))
    assert first["recent_actions"].tolist() == [[0, 0, 1, 0, 0, 0], [1, 0, 0, 0, 0, 0]]
    first["action"] = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])  # one-hot actions are taken as they are
    second = memory._step(first, TensorDict({}, [2]))
    assert second["recent_actions"].tolist() == [[0, 1, 0, 0, 0, 1], [0, 1, 0, 1, 0, 0]]
    second["action"] = torch.tensor([3, 0])
    with pytest.raises(ValueError, match="outside"):
        memory._step(second, TensorDict({}, [2]))


def test_a_partial_reset_clears_only_its_sub_env():
    memory = RecentActions(steps=1, num_actions=4)
    td = memory._reset(None, TensorDict({}, [2]))
    td["action"] = torch.tensor([1, 3])
    td = memory._step(td, TensorDict({}, [2]))
    td["_reset"] = torch.tensor([[True], [False]])
    fresh = memory._reset(td, TensorDict({}, [2]))
    assert fresh["recent_actions"].tolist() == [[0, 0, 0, 0], [0, 0, 0, 1]]


def test_the_config_key_appends_the_macros_the_policy_chose_to_its_observation():
    _, plain = ppo_rollout(4, recent_actions=0)
    env, td = ppo_rollout(4, recent_actions=2)
    a = env.action_spec.space.n  # read from the env: the transform was given no num_actions
    assert td["observation"].shape[-1] == plain["observation"].shape[-1] + 2 * a
    seen = td["next", "recent_actions"]
    one_hot = torch.nn.functional.one_hot(td["action"], a).float()
    torch.testing.assert_close(seen[:, :, :a], one_hot)  # the newest is the macro just taken
    torch.testing.assert_close(seen[:, 1:, a:], one_hot[:, :-1])  # then the one before it
    assert td["recent_actions"][:, 0].sum() == 0  # nothing before the episode's first macro
    torch.testing.assert_close(td["observation"][..., -2 * a:], td["recent_actions"])
