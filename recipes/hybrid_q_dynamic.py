"""Hybrid Q-learning (the thesis's future work) in the `dynamic` maze, composed from the library's parts: a Q-table
on the grid state plus a bounded neural residual on local sensing, Q(s, a) = T[s, a] + f(o, a) (docs/hybrid_q.md).

    python recipes/hybrid_q_dynamic.py [key=value ...]            # --help lists every key; layout=simple too
"""
import functools
import sys

import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs import Compose, TransformedEnv
from torchrl.modules import EGreedyModule, QValueModule
from torchrl.objectives import SoftUpdate

from guidedog.algorithms.common import linear, observation_transforms, reward_transform
from guidedog.algorithms.hybrid_q import LOCAL_OBSERVATION, HybridQConfig, grid_of, local_keys
from guidedog.algorithms.parts import OffPolicyParts
from guidedog.algorithms.q import grid_state
from guidedog.envs import make_env, resolve_layout
from guidedog.envs.transforms import EpisodeStatistics, FlatObservation
from guidedog.errors import one_line_errors
from guidedog.modules import HybridQ, distance_prior
from guidedog.objectives import HybridQLoss
from guidedog.training import assemble, config_from_cli, open_folder
from guidedog.training.envs import uses_curriculum, world_options


def world(cfg, layout, num_envs, seed, curriculum, training=False):
    """Named keys; as transforms: the flat observation, the residual's local one (no position), the grid state."""
    env = make_env(layout, num_envs=num_envs, seed=seed, **world_options(cfg, curriculum, training))
    local = [FlatObservation(local_keys(cfg), out_key=LOCAL_OBSERVATION)] if cfg.residual_inputs == "local" else []
    grid = grid_state(cfg, layout)  # cell, heading bin (and the obstacle-ahead bit with obstacle_range > 0)
    return TransformedEnv(env, Compose(*observation_transforms(cfg), *local, grid,
                                       reward_transform(cfg, layout), EpisodeStatistics()))


def main(argv):
    cfg = config_from_cli(HybridQConfig(algorithm="hybrid_q", layout="dynamic"), argv)  # resume= reads the saved one
    with one_line_errors():
        layout = resolve_layout(cfg.layout)
        folder = open_folder(cfg)  # runs/<algorithm>_<layout>_s<seed>, locked until the run ends
        torch.manual_seed(cfg.seed)
        env = world(cfg, layout, cfg.num_envs, cfg.seed, uses_curriculum(cfg), training=True)

        # table + residual from the env's specs (optionally the table starts from the A* distance prior)
        key = LOCAL_OBSERVATION if cfg.residual_inputs == "local" else "observation"
        qnet = HybridQ(int(env.observation_spec["state"].space.n), int(env.observation_spec[key].shape[-1]),
                       int(env.action_spec.n), hidden=tuple(cfg.hidden), init=cfg.init,
                       residual_bound=cfg.residual_bound, observation_key=key)
        if cfg.astar_init:
            qnet.init_table_from(distance_prior(layout, grid_of(env), scale=cfg.astar_scale) + cfg.init)
        greedy = TensorDictSequential(qnet, QValueModule(spec=env.action_spec_unbatched))  # argmax of T + f
        explore = EGreedyModule(env.action_spec, eps_init=cfg.eps_init, eps_end=cfg.eps_end,
                                annealing_num_steps=max(cfg.eps_frames, 1))
        # the hybrid TD loss (the table's step alpha, the residual's Adam), a Polyak target copy of the residual
        loss = HybridQLoss(qnet, gamma=cfg.gamma, alpha=cfg.alpha, delay_residual=cfg.target_tau > 0,
                           loss_function=cfg.loss, coupling=cfg.coupling, next_action=cfg.next_action)
        target = SoftUpdate(loss, tau=cfg.target_tau) if loss.delay_residual else None
        optimizer = torch.optim.Adam(qnet.residual.parameters(), lr=cfg.lr)

        def schedules(frames):
            loss.alpha = linear(cfg.alpha, cfg.alpha_end, frames, cfg.alpha_frames)
            loss.residual_weight = 1.0 if frames >= cfg.residual_starts else 0.0
            return {"epsilon": float(explore.eps), "lr": cfg.lr, "alpha": loss.alpha}

        modules = {"qtable": qnet.qtable, "residual": qnet.residual, "explore": explore,
                   **({"residual_target": loss.target_residual_params} if target else {})}
        online = cfg.replay_size == 0
        parts = OffPolicyParts(  # with replay, each batch updates online first, then replayed minibatches
            policy=TensorDictSequential(greedy, explore), greedy=greedy, loss=loss, modules=modules,
            frames_per_batch=cfg.frames_per_batch or cfg.num_envs, optimizer=optimizer, target_updater=target,
            exploration=explore, replay_size=cfg.replay_size, batch_size=cfg.batch_size,
            updates_per_batch=1 if online else cfg.updates_per_batch, learning_starts=0 if online else
            cfg.learning_starts, schedules=schedules, online_update=True, replay_keys=list(loss.in_keys))
        # the library's trainer: collector, curriculum, records, progress, evaluation, checkpoints, logger, summary
        with folder:
            return assemble(cfg, "off_policy", folder, layout, functools.partial(world, cfg, layout), env, parts).fit()


if __name__ == "__main__":
    main(sys.argv[1:])
