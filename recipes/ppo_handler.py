"""PPO that guides a person (issue 16): the `dynamic` maze with the handler on the harness behind the dog, a reward
that minds the handler, composed from the library's parts as recipes/ppo_dynamic.py is.

    python recipes/ppo_handler.py [key=value ...]                 # --help lists every key; handler_side=right too
    python recipes/ppo_handler.py handler_collision_reward=0 handler_clearance_reward=0 end_on=[] average_from=0 \
        total_frames=600000 num_envs=64 frames_per_batch=2048 epochs=4 minibatch_size=256 run_dir=runs/warmup
    python recipes/ppo_handler.py init_from=runs/warmup           # then the handler-aware reward, from its weights
    guidedog eval runs/ppo_dynamic_s0_handler episodes=100        # team success of the final policy
    python benchmarks/handler.py                                  # both stages for 3 seeds: the issue's table

What changes against ppo_dynamic: ``handler=on`` (the world gains the handler; the policy reads its position,
velocity, harness tension and "handler collided" bit besides the thesis's keys), and two reward terms for it
(:class:`~guidedog.envs.transforms.HandlerReward`): -0.5 for each macro the handler touches a wall or a pedestrian,
and clearance shaping, -1 per metre the handler's clearance falls short of 0.15 m, paid before it touches
anything; training episodes end at the handler's first collision (``end_on``); the arcs (``arcs=true``: the dog
turns while it walks, so its handler follows a curve instead of being swung round an on-the-spot turn); the
handler's clearance observed; a bigger learner than ppo_dynamic's for 2.4M macro-steps on the fast body (128
sub-envs, 8192-frame batches, 8 epochs of 1024-frame minibatches), its final policy the mean of the weights of
the second half (``average_from``), every evaluation on the quadruped; the LiDAR's near field as its own input
(``lidar_proximity=1.0``: the dog sees the last metre before a wall on a steep scale). Everything else is
ppo_dynamic's (progress shaping, the free-cell start curriculum). The warm-up (the second command above) is
ppo_dynamic's learner for 600k frames with the handler in tow: it learns the maze, the fine-tune learns to mind
the handler.

Why two stages: from scratch, the handler's penalties stop the dog before it learns to walk. A random dog jams
its handler against walls ~150 macros an episode, and standing still is the only safe thing (measured on the
fast body, 600k frames: with -1 / -2 per metre, and with -0.2 / -0.5, the greedy policy waited out every
episode). The same PPO with the terms at 0 learnt the maze with the handler in tow (100% success, 26 handler
collisions an episode), and a fine-tune from it with the terms on halved those collisions (docs/handler.md).
"""

import functools
import sys
from pathlib import Path

import torch
from torchrl.envs import Compose, TransformedEnv
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from guidedog.algorithms.common import handler_reward, linear, observation_transforms, reward_transform
from guidedog.algorithms.parts import OnPolicyParts
from guidedog.algorithms.ppo import PPOConfig
from guidedog.config import ConfigError
from guidedog.envs import make_env, resolve_layout
from guidedog.envs.flat import DEFAULT_OBSERVATION_KEYS
from guidedog.envs.transforms import EpisodeStatistics
from guidedog.errors import one_line_errors
from guidedog.modules import make_actor_critic, trunk_and_heads
from guidedog.training import assemble, config_from_cli, open_folder
from guidedog.training.envs import uses_curriculum, world_options

DEFAULTS = dict(algorithm="ppo", layout="dynamic", handler=True, handler_collision_reward=-0.5,
                handler_clearance_reward=-1.0, handler_clearance_margin=0.15,
                lr_end=0.0,  # measured so (docs/handler.md); ppo's default now ends at 1e-4
                arcs=True,  # the dog steers while it walks: team success 0% -> 52% on the quadruped (docs/handler.md)
                body="fast", end_on=("handler_collision",),
                # the handler's clearance observed beside its position: team success 73% -> 82% over 3 seeds
                observation_keys=(*DEFAULT_OBSERVATION_KEYS, "handler_clearance"),
                # the bigger learner for 4x the frames, last.pt the mean of the second half's weights: team success
                # 85% -> 89.7% over 3 seeds (docs/handler.md); evaluations (on the quadruped) every 200k frames
                num_envs=128, frames_per_batch=8192, epochs=8, minibatch_size=1024, total_frames=2_400_000,
                average_from=1_200_000, eval_every=200_000,
                # the LiDAR's near field (1 - range / 1 m, clipped) as its own input, in both stages: team success
                # 89.1% -> 92.1% over 3 seeds, 300 episodes each (docs/handler.md)
                lidar_proximity=1.0)


def world(cfg, layout, num_envs, seed, curriculum, training=False):
    """The batched world with the handler (world_options passes handler=True and its knobs); the transforms: the
    flat observation (the handler's keys appended to the thesis's; frame_stack: the last N), the dog's reward,
    the handler's terms added to it, and per-episode totals with the handler's (collisions, near misses,
    clearance, path, tension, team arrival)."""
    env = make_env(layout, num_envs=num_envs, seed=seed, **world_options(cfg, curriculum, training))
    handler = handler_reward(cfg)  # HandlerReward with the config's weights
    return TransformedEnv(env, Compose(*observation_transforms(cfg), reward_transform(cfg, layout), handler,
                                       EpisodeStatistics(handler=True)))


def main(argv):
    cfg = config_from_cli(PPOConfig(**DEFAULTS), argv)  # resume= reads the saved config
    with one_line_errors():
        if cfg.recurrent:  # this recipe builds the feed-forward network itself: refuse rather than ignore the key
            raise ConfigError(f"config key 'recurrent': {Path(__file__).name} composes the feed-forward PPO; train "
                              "recurrent=lstm with `guidedog train ppo` or recipes/ppo_generalise.py")
        layout = resolve_layout(cfg.layout)
        folder = open_folder(cfg)  # runs/ppo_dynamic_s<seed>_handler, locked until the run ends
        torch.manual_seed(cfg.seed)
        env = world(cfg, layout, cfg.num_envs, cfg.seed, uses_curriculum(cfg), training=True)

        # modules from the env's specs (the flat observation has the handler's 6 entries more than ppo_dynamic's)
        model = make_actor_critic(env, shared=tuple(cfg.shared), actor_hidden=tuple(cfg.actor_hidden),
                                  critic_hidden=tuple(cfg.critic_hidden))
        actor, critic = model.get_policy_operator(), model.get_value_operator()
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
        with folder:  # the trainer and its hooks; evaluations report team success beside success
            return assemble(cfg, "on_policy", folder, layout, functools.partial(world, cfg, layout), env, parts).fit()


if __name__ == "__main__":
    main(sys.argv[1:])
