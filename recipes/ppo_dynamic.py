"""PPO in the `dynamic` maze (walls and five moving pedestrians): the main job, composed from the library's parts.

    python recipes/ppo_dynamic.py [key=value ...]                 # --help lists every key; layout=simple too
    python recipes/ppo_dynamic.py resume=runs/ppo_dynamic_s0 total_frames=1200000
"""

import functools
import sys
from pathlib import Path

import torch
from torchrl.envs import Compose, TransformedEnv
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from guidedog.algorithms.common import linear, observation_transforms, reward_transform
from guidedog.algorithms.parts import OnPolicyParts
from guidedog.algorithms.ppo import PPOConfig
from guidedog.config import ConfigError
from guidedog.envs import make_env, resolve_layout
from guidedog.envs.transforms import EpisodeStatistics
from guidedog.errors import one_line_errors
from guidedog.modules import make_actor_critic, trunk_and_heads
from guidedog.training import assemble, config_from_cli, open_folder
from guidedog.training.envs import uses_curriculum, world_options


def world(cfg, layout, num_envs, seed, curriculum, training=False):
    """The batched world emits named keys (lidar, gps, goal_vector, events, ...); transforms make what PPO reads:
    the flat observation (frame_stack: the last N), the reward, per-episode totals (curriculum starts and time
    limits: options)."""
    env = make_env(layout, num_envs=num_envs, seed=seed, **world_options(cfg, curriculum, training))
    reward = reward_transform(cfg, layout)  # progress shaping (default) or the thesis's scheme
    return TransformedEnv(env, Compose(*observation_transforms(cfg), reward, EpisodeStatistics()))


def main(argv):
    cfg = config_from_cli(PPOConfig(algorithm="ppo", layout="dynamic"), argv)  # resume= reads the saved config
    with one_line_errors():
        if cfg.recurrent:  # this recipe builds the feed-forward network itself: refuse rather than ignore the key
            raise ConfigError(f"config key 'recurrent': {Path(__file__).name} composes the feed-forward PPO; train "
                              "recurrent=lstm with `guidedog train ppo` or recipes/ppo_generalise.py")
        layout = resolve_layout(cfg.layout)
        folder = open_folder(cfg)  # runs/<algorithm>_<layout>_s<seed>, locked until the run ends
        torch.manual_seed(cfg.seed)
        env = world(cfg, layout, cfg.num_envs, cfg.seed, uses_curriculum(cfg), training=True)

        # modules from the env's specs: a shared trunk, an actor head (Categorical over the macros), a critic head
        model = make_actor_critic(env, shared=tuple(cfg.shared), actor_hidden=tuple(cfg.actor_hidden),
                                  critic_hidden=tuple(cfg.critic_hidden))
        actor, critic = model.get_policy_operator(), model.get_value_operator()

        # TorchRL's GAE and clipped PPO loss; Adam with the learning rate decaying linearly to lr_end
        advantage = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=critic, average_gae=False)
        trunk, actor_head, critic_head = trunk_and_heads(model)  # the loss holds the heads; the trunk runs first
        loss = ClipPPOLoss(actor_head, critic_head, clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coef,
                           critic_coeff=cfg.critic_coef, normalize_advantage=cfg.normalize_advantage)
        optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)

        def schedules(frames):
            for group in optimizer.param_groups:
                group["lr"] = linear(cfg.lr, cfg.lr_end, frames, cfg.total_frames)
            return {"lr": optimizer.param_groups[0]["lr"]}

        parts = OnPolicyParts(policy=actor, greedy=actor, loss=loss, advantage=advantage,
                              modules={"actor_critic": model}, optimizer=optimizer,
                              frames_per_batch=cfg.frames_per_batch, epochs=cfg.epochs,
                              minibatch_size=cfg.minibatch_size, grad_clip=cfg.max_grad_norm, schedules=schedules,
                              trunk=trunk)

        # the library's trainer: the collector, and hooks for the curriculum, records, progress bar, greedy
        # evaluation, checkpoints, the logger (csv | tensorboard | wandb) and the summary (plots, GIF)
        with folder:
            return assemble(cfg, "on_policy", folder, layout, functools.partial(world, cfg, layout), env, parts).fit()


if __name__ == "__main__":
    main(sys.argv[1:])
