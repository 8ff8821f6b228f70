"""DQN (the thesis's eq. 2): TorchRL's DQNLoss + a target network, replay, decaying epsilon-greedy."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictSequential
from torchrl.modules import EGreedyModule, QValueModule
from torchrl.objectives import DQNLoss, HardUpdate

from guidedog.algorithms.common import NavigationConfig, check_epsilon, env_transforms, linear
from guidedog.algorithms.parts import OffPolicyParts
from guidedog.algorithms.registry import Algorithm, register
from guidedog.config import option
from guidedog.modules import make_q_network


@dataclass
class DQNConfig(NavigationConfig):
    """Reward and curriculum as tabular ``q``'s tuned defaults: a greedy argmax policy stalls on WAIT unless
    waiting forever costs far more than a collision (docs/results.md)."""

    total_frames: int = option(300_000, "macro-steps to train for (about 8 minutes on 2 cores)",
                               minimum=1)
    step_cost: float = option(0.1, "progress scheme: cost per macro-step")
    progress_scale: float = option(2.0, "progress reward per metre of geodesic distance gained")
    curriculum_start: float = option(0.8, "probability of starting on a random route cell at frame 0")
    curriculum_end: float = option(0.2, "... at frame curriculum_frames (fixed-start evaluation is unaffected)")
    curriculum_frames: int = option(250_000, "frames over which the start curriculum anneals")
    eval_every: int = option(25_000, "frames between greedy evaluations (the best one is kept in best.pt)",
                             minimum=0)
    gamma: float = option(0.99, "discount", minimum=0, maximum=1)
    lr: float = option(5e-4, "Adam learning rate at frame 0 (linear to lr_end at total_frames)", minimum=0, maximum=1)
    lr_end: float = option(5e-5, "Adam learning rate at total_frames: a constant rate kept the greedy policy "
                                 "flipping to the end (dynamic seed 2: final 83%; annealed to 5e-5: 98%)",
                           minimum=0, maximum=1)
    hidden: tuple[int, ...] = option((256, 256), "Q-network hidden sizes; the thesis-sized net is (256, 512, 256)",
                                     minimum=1)
    replay_size: int = option(200_000, "replay buffer capacity (transitions)")
    batch_size: int = option(256, "replay minibatch")
    frames_per_batch: int = option(64, "frames collected between updates (all envs together)")
    updates_per_batch: int = option(4, "gradient steps per collected batch")
    learning_starts: int = option(5_000, "random-action frames before learning")
    target_update: int = option(2_000, "frames between hard target-network updates")
    eps_init: float = option(1.0, "epsilon at frame 0", minimum=0, maximum=1)
    eps_end: float = option(0.05, "epsilon after eps_frames", minimum=0, maximum=1)
    eps_frames: int = option(100_000, "frames over which epsilon anneals linearly")
    loss: str = option("huber", "huber | mse", choices=("huber", "mse"))
    double_dqn: bool = option(True, "double DQN target")

    def __post_init__(self):
        super().__post_init__()
        check_epsilon(self)


def transforms(cfg: DQNConfig, layout) -> list:
    return env_transforms(cfg, layout)


def build(cfg: DQNConfig, env) -> OffPolicyParts:
    if cfg.loss not in ("huber", "mse"):
        raise ValueError(f"loss must be 'huber' or 'mse', got {cfg.loss!r}")
    qnet = make_q_network(env, hidden=tuple(cfg.hidden))
    greedy = TensorDictSequential(qnet, QValueModule(spec=env.action_spec_unbatched))
    explore = EGreedyModule(env.action_spec, eps_init=cfg.eps_init, eps_end=cfg.eps_end,
                            annealing_num_steps=max(cfg.eps_frames, 1))
    loss = DQNLoss(greedy, action_space=env.action_spec, delay_value=True, double_dqn=cfg.double_dqn,
                   loss_function="smooth_l1" if cfg.loss == "huber" else "l2")
    loss.make_value_estimator(gamma=cfg.gamma)
    # HardUpdate counts calls: the loop calls it once per gradient step
    updates_per_target = max(1, cfg.target_update * cfg.updates_per_batch // max(cfg.frames_per_batch, 1))
    target = HardUpdate(loss, value_network_update_interval=updates_per_target)
    optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.lr)

    def schedules(frames: int) -> dict:
        lr = linear(cfg.lr, cfg.lr_end, frames, cfg.total_frames)
        for group in optimizer.param_groups:
            group["lr"] = lr
        return {"epsilon": float(explore.eps), "lr": lr}

    return OffPolicyParts(
        policy=TensorDictSequential(greedy, explore), greedy=greedy, loss=loss,
        modules={"loss": loss, "explore": explore}, frames_per_batch=cfg.frames_per_batch, optimizer=optimizer,
        target_updater=target, exploration=explore, replay_size=cfg.replay_size, batch_size=cfg.batch_size,
        updates_per_batch=cfg.updates_per_batch, learning_starts=cfg.learning_starts, schedules=schedules,
        replay_keys=list(loss.in_keys),
    )


register(Algorithm("dqn", DQNConfig, build, transforms, "off_policy", "DQN with replay and a target network"))
