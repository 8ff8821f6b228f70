"""DQN (the thesis's eq. 2) in the `dynamic` maze, composed from the library's parts: TorchRL's DQNLoss with a
double-DQN target, a hard-updated target network, replay and a decaying epsilon-greedy policy.

    python recipes/dqn_dynamic.py [key=value ...]                 # --help lists every key; layout=simple too
"""

import functools
import sys

import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs import Compose, TransformedEnv
from torchrl.modules import EGreedyModule, QValueModule
from torchrl.objectives import DQNLoss, HardUpdate

from guidedog.algorithms.common import linear, observation_transforms, reward_transform
from guidedog.algorithms.dqn import DQNConfig
from guidedog.algorithms.parts import OffPolicyParts
from guidedog.envs import make_env, resolve_layout
from guidedog.envs.transforms import EpisodeStatistics
from guidedog.errors import one_line_errors
from guidedog.modules import make_q_network
from guidedog.training import assemble, config_from_cli, open_folder
from guidedog.training.envs import uses_curriculum, world_options


def world(cfg, layout, num_envs, seed, curriculum, training=False):
    """Named keys from the world; the flat observation (frame_stack: the last N), the reward and per-episode
    totals as transforms."""
    env = make_env(layout, num_envs=num_envs, seed=seed, **world_options(cfg, curriculum, training))
    reward = reward_transform(cfg, layout)  # progress shaping (default) or the thesis's scheme
    return TransformedEnv(env, Compose(*observation_transforms(cfg), reward, EpisodeStatistics()))


def main(argv):
    cfg = config_from_cli(DQNConfig(algorithm="dqn", layout="dynamic"), argv)  # resume= reads the saved config
    with one_line_errors():
        layout = resolve_layout(cfg.layout)
        folder = open_folder(cfg)  # runs/<algorithm>_<layout>_s<seed>, locked until the run ends
        torch.manual_seed(cfg.seed)
        env = world(cfg, layout, cfg.num_envs, cfg.seed, uses_curriculum(cfg), training=True)

        # a Q-network from the env's specs; greedy = argmax, exploration = epsilon-greedy annealed over eps_frames
        qnet = make_q_network(env, hidden=tuple(cfg.hidden))
        greedy = TensorDictSequential(qnet, QValueModule(spec=env.action_spec_unbatched))
        explore = EGreedyModule(env.action_spec, eps_init=cfg.eps_init, eps_end=cfg.eps_end,
                                annealing_num_steps=max(cfg.eps_frames, 1))

        # the loss, its target network (HardUpdate counts gradient steps) and Adam
        loss = DQNLoss(greedy, action_space=env.action_spec, delay_value=True, double_dqn=cfg.double_dqn,
                       loss_function={"huber": "smooth_l1", "mse": "l2"}[cfg.loss])
        loss.make_value_estimator(gamma=cfg.gamma)
        target = HardUpdate(loss, value_network_update_interval=max(
            1, cfg.target_update * cfg.updates_per_batch // cfg.frames_per_batch))
        optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.lr)

        def schedules(frames):  # the learning rate, linear from lr to lr_end over the run
            for group in optimizer.param_groups:
                group["lr"] = linear(cfg.lr, cfg.lr_end, frames, cfg.total_frames)
            return {"epsilon": float(explore.eps), "lr": optimizer.param_groups[0]["lr"]}

        # replay: the trainer's off-policy updater keeps a buffer of replay_size transitions of these keys
        parts = OffPolicyParts(
            policy=TensorDictSequential(greedy, explore), greedy=greedy, loss=loss,
            modules={"loss": loss, "explore": explore}, frames_per_batch=cfg.frames_per_batch, optimizer=optimizer,
            target_updater=target, exploration=explore, replay_size=cfg.replay_size, batch_size=cfg.batch_size,
            updates_per_batch=cfg.updates_per_batch, learning_starts=cfg.learning_starts,
            schedules=schedules, replay_keys=list(loss.in_keys))

        # the library's trainer: collector, curriculum, records, progress, evaluation, checkpoints, logger, summary
        with folder:
            return assemble(cfg, "off_policy", folder, layout, functools.partial(world, cfg, layout), env, parts).fit()


if __name__ == "__main__":
    main(sys.argv[1:])
