"""Tabular Q-learning (the thesis's eq. 1) in the `dynamic` maze, composed from the library's parts: a Q-table on
the grid state (cell x heading bin), epsilon-greedy exploration, the TD update online and on replayed batches.

    python recipes/q_dynamic.py [key=value ...]                   # --help lists every key; layout=simple too
"""

import functools
import sys

import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs import Compose, TransformedEnv
from torchrl.modules import EGreedyModule, QValueModule

from guidedog.algorithms.common import linear, observation_transforms, reward_transform
from guidedog.algorithms.parts import OffPolicyParts
from guidedog.algorithms.q import QConfig, average_rate, grid_state
from guidedog.collectors.n_step import NStepTransitions
from guidedog.envs import make_env, resolve_layout
from guidedog.envs.transforms import EpisodeStatistics
from guidedog.errors import one_line_errors
from guidedog.modules import QTable, QTableAverage
from guidedog.objectives import TabularQLoss
from guidedog.training import assemble, config_from_cli, open_folder
from guidedog.training.envs import uses_curriculum, world_options


def world(cfg, layout, num_envs, seed, curriculum, training=False):
    """Named keys from the world; as transforms: the grid state the table is indexed by ("state", from gps and
    heading), the reward and per-episode totals (and the flat observation, unused by the table)."""
    env = make_env(layout, num_envs=num_envs, seed=seed, **world_options(cfg, curriculum, training))
    grid = grid_state(cfg, layout)  # cell, heading bin (and the obstacle-ahead bit with obstacle_range > 0)
    reward = reward_transform(cfg, layout)  # progress shaping (default) or the thesis's scheme
    # the flat observation (with visit_memory / novelty_reward, VisitMemory before it) as every algorithm's
    return TransformedEnv(env, Compose(*observation_transforms(cfg), grid, reward, EpisodeStatistics()))


def main(argv):
    cfg = config_from_cli(QConfig(algorithm="q", layout="dynamic"), argv)  # resume= reads the saved config
    with one_line_errors():
        layout = resolve_layout(cfg.layout)
        folder = open_folder(cfg)  # runs/<algorithm>_<layout>_s<seed>, locked until the run ends
        torch.manual_seed(cfg.seed)
        env = world(cfg, layout, cfg.num_envs, cfg.seed, uses_curriculum(cfg), training=True)

        # the table (states from the grid transform's spec x macros), greedy argmax and epsilon-greedy
        # (visits: the update count of each entry, for visit_steps; average: the table's running average)
        table = QTable(int(env.observation_spec["state"].space.n), int(env.action_spec.n), init=cfg.init,
                       visits=cfg.visit_steps, average=cfg.average_frames > 0)
        argmax = QValueModule(spec=env.action_spec_unbatched)
        acting = TensorDictSequential(table, argmax)  # exploration acts on the live table
        # the greedy policy (evaluations, last.pt): the table, or with average_frames its running average
        greedy = TensorDictSequential(QTableAverage(table), argmax) if cfg.average_frames else acting
        explore = EGreedyModule(env.action_spec, eps_init=cfg.eps_init, eps_end=cfg.eps_end,
                                annealing_num_steps=max(cfg.eps_frames, 1))

        # the TD update Q += alpha (r + gamma max Q' - Q), with the step size annealed over alpha_frames
        # (visit_steps: and at least 1 / (n + 1) for an entry's (n + 1)-th update; consistent, action_gap: the
        # action-gap operators of Bellemare et al. 2016)
        loss = TabularQLoss(table, gamma=cfg.gamma, alpha=cfg.alpha, visit_steps=cfg.visit_steps,
                            average_rate=average_rate(cfg), consistent=cfg.consistent, action_gap=cfg.action_gap)
        n_step = NStepTransitions(cfg.n_steps, cfg.gamma) if cfg.n_steps > 1 else None  # n-step TD targets

        def schedules(frames):
            loss.alpha = linear(cfg.alpha, cfg.alpha_end, frames, cfg.alpha_frames)
            return {"epsilon": float(explore.eps), "lr": loss.alpha}

        # one batch per macro-step of all robots: updated online, then on replay_size-buffer minibatches
        parts = OffPolicyParts(
            policy=TensorDictSequential(acting, explore), greedy=greedy, loss=loss,
            modules={"qtable": table, "explore": explore}, frames_per_batch=cfg.num_envs, exploration=explore,
            replay_size=cfg.replay_size, batch_size=cfg.batch_size, updates_per_batch=cfg.updates_per_batch,
            online_update=True, replay_keys=list(loss.in_keys) + ([loss.tensor_keys.discount] if n_step else []),
            schedules=schedules, n_step=n_step)

        # the library's trainer: collector, curriculum, records, progress, evaluation, checkpoints, logger, summary
        with folder:
            return assemble(cfg, "off_policy", folder, layout, functools.partial(world, cfg, layout), env, parts).fit()


if __name__ == "__main__":
    main(sys.argv[1:])
