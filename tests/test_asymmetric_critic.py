"""The asymmetric actor-critic (PPO's ``critic_keys``): the critic reads privileged keys, the policy never does."""

import pytest
import torch
from torchrl.envs import Compose, TransformedEnv

from guidedog.algorithms import get_algorithm
from guidedog.config import ConfigError
from guidedog.envs import make_env, resolve_layout
from guidedog.training import train
from guidedog.training.evaluation import evaluate_run

PPO = get_algorithm("ppo")
PRIVILEGED = ("geodesic_distance", "route_hint")


@pytest.mark.parametrize("recurrent", ["", "lstm"])
def test_the_critic_reads_the_privileged_keys_and_the_policy_does_not(recurrent):
    torch.manual_seed(0)
    cfg = PPO.default_config(observation_mode="map_free", critic_keys=PRIVILEGED, recurrent=recurrent,
                             recurrent_hidden=16, shared=(32,), actor_hidden=(16,), critic_hidden=(16,))
    env = TransformedEnv(make_env("simple", num_envs=3, seed=0),
                         Compose(*PPO.transforms(cfg, resolve_layout("simple"))))
    parts = PPO.build(cfg, env)
    td = env.reset()
    # the privileged vector is the geodesic distance (scaled 1/10) and the route hint, beside a map-free observation
    assert td["critic_observation"].shape == (3, 3)
    torch.testing.assert_close(td["critic_observation"][:, 0], td["geodesic_distance"][:, 0].float() / 10)
    torch.testing.assert_close(td["critic_observation"][:, 1:], td["route_hint"].float())
    assert td["observation"].shape[-1] == env.observation_spec["observation"].shape[-1]
    actor, value = parts.policy, parts.advantage.value_network
    changed = td.clone()
    changed["critic_observation"] = td["critic_observation"] + 5.0
    with torch.no_grad():
        a, b = actor(td.clone())["logits"], actor(changed.clone())["logits"]
        v, w = value(td.clone())["state_value"], value(changed.clone())["state_value"]
    torch.testing.assert_close(a, b)  # the policy is blind to the privileged keys
    assert not torch.allclose(v, w)  # the value function is not


def test_a_tiny_run_with_a_privileged_critic_trains_and_evaluates(tmp_path):
    train("ppo", run_dir=str(tmp_path / "run"), layout="simple", observation_mode="map_free", recurrent="lstm",
          critic_keys=list(PRIVILEGED), num_envs=2, frames_per_batch=64, minibatch_size=32, eval_episodes=1,
          time_limit=20, media=False, progress=False, total_frames=128)
    result = evaluate_run(tmp_path / "run", episodes=2)
    assert result["episodes"] == 2 and result["frames"] == 128


def test_an_unknown_critic_key_is_refused_by_name():
    with pytest.raises(ConfigError, match="'critic_keys'.*geodesic_distanse"):
        PPO.default_config(critic_keys=("geodesic_distanse",))
