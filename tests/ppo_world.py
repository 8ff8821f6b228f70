"""The batched world through PPO's own transforms for a config, for the tests of the keys that add to the
network's observation (``visit_memory``, ``recent_actions``, ``lidar_proximity``)."""

from torchrl.envs import Compose, TransformedEnv

from guidedog.algorithms import get_algorithm
from guidedog.envs import make_env, resolve_layout


def ppo_rollout(steps: int, **config):
    """(env, rollout): two fast-body sub-envs on ``simple``, ``map_free`` observations plus ``config``, ``steps``
    macros without stopping at episode ends."""
    ppo = get_algorithm("ppo")
    cfg = ppo.default_config(observation_mode="map_free", **config)
    env = TransformedEnv(make_env("simple", num_envs=2, seed=0, body="fast"),
                         Compose(*ppo.transforms(cfg, resolve_layout("simple"))))
    return env, env.rollout(steps, break_when_any_done=False)
