"""PPO (the thesis's eq. 3): TorchRL's ClipPPOLoss + GAE on a shared-trunk actor-critic, feed-forward or (``recurrent=
lstm``) with an LSTM after the trunk, updated on whole sub-env sequences (:mod:`guidedog.modules.recurrent`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from guidedog.algorithms.common import NavigationConfig, env_transforms, linear
from guidedog.algorithms.parts import OnPolicyParts
from guidedog.algorithms.registry import Algorithm, register
from guidedog.config import ConfigError, option, redefault
from guidedog.envs.flat import resolve_scales
from guidedog.envs.transforms import FlatObservation
from guidedog.modules import (
    RECURRENT_KEYS,
    make_actor_critic,
    make_recurrent_actor_critic,
    recurrent_transforms,
    trunk_and_heads,
)

CRITIC_KEY = "critic_observation"  # the critic's privileged vector (config key critic_keys)


@dataclass
class PPOConfig(NavigationConfig):
    """Defaults measured on both mazes (docs/results.md). Training walks the fast body and every evaluation the
    quadruped: 600k fast-body frames take 3-5 minutes, a third of the quadruped's 300k, and its policies transfer
    (docs/mazes.md, the fast body). A training episode ends at its first collision (``end_on``): with only the
    progress reward's -1, `dynamic` ended at 79% collision-free; ending there, at 82-93% on every seed.
    Curriculum starts lie on any free cell, not only on the A* route: a policy that also reads the goal vector
    learns "head for the goal" and, started only on the route, never learns the side regions of `simple` that lie
    towards the goal through a wall (seed 1 looped there)."""

    total_frames: int = option(600_000, "macro-steps to train for (3-5 minutes on 2 cores on the fast body)",
                               minimum=1)
    num_envs: int = redefault(NavigationConfig, "num_envs", 64)
    body: str = redefault(NavigationConfig, "body", "fast", "the walker trained on: fast (default; the quadruped's "
                          "macros moved as a box, ~50x the experience per second, while every evaluation walks "
                          "the quadruped: eval_body) | quadruped (the physics robot)")
    end_on: tuple[str, ...] = redefault(NavigationConfig, "end_on", ("collision",))
    curriculum_start: float = option(0.8, "probability of a curriculum start (a random free cell) at frame 0")
    curriculum_end: float = option(0.2, "... at frame curriculum_frames (fixed-start evaluation is unaffected)")
    curriculum_frames: int = option(250_000, "frames over which the start curriculum anneals")
    curriculum_cells: str = option("free", "where a curriculum start lies: route (a cell of the A* route) | free "
                                           "(any free cell that reaches the goal)", choices=("route", "free"))
    gamma: float = option(0.99, "discount", minimum=0, maximum=1)
    gae_lambda: float = option(0.95, "GAE lambda", minimum=0, maximum=1)
    lr: float = option(3e-4, "Adam learning rate at frame 0 (annealed linearly to lr_end)",
                       minimum=0, maximum=1)
    lr_end: float = option(1e-4, "learning rate at total_frames: not 0, so the policy keeps improving to the end "
                                 "(annealed to 0, `simple` seed 1's greedy policy lost the maze after 154k frames)")
    shared: tuple[int, ...] = option((128,), "shared trunk sizes", minimum=1)
    actor_hidden: tuple[int, ...] = option((64,), "actor head hidden sizes", minimum=1)
    critic_hidden: tuple[int, ...] = option((64,), "critic head hidden sizes", minimum=1)
    frames_per_batch: int = option(2048, "frames per PPO iteration (all envs together)")
    epochs: int = option(4, "passes over each batch")
    minibatch_size: int = option(256, "frames per gradient step")
    clip_epsilon: float = option(0.2, "PPO ratio clip")
    entropy_coef: float = option(0.01, "entropy bonus weight")
    critic_coef: float = option(0.5, "value loss weight")
    normalize_advantage: bool = option(True, "normalise advantages per minibatch")
    max_grad_norm: float = option(0.5, "gradient clipping norm")
    recurrent: str = option("", "'' (feed-forward) | lstm: an LSTM after the shared trunk, its state carried through "
                                "each episode and reset at its start (a memory for map_free); updates run on whole "
                                "sub-env sequences, minibatch_size // T of them each (T: a batch's steps per sub-env)",
                            choices=("", "lstm"))
    recurrent_hidden: int = option(128, "recurrent=lstm: the LSTM's hidden size", minimum=1)
    critic_keys: tuple[str, ...] = option((), "env keys only the critic reads (an asymmetric actor-critic: "
                                              "privileged state for the value function, never the policy), packed "
                                              "and scaled as observation_keys are, e.g. [geodesic_distance,"
                                              "route_hint] for a map_free dog; empty: the critic reads what the "
                                              "actor does")

    def __post_init__(self):
        super().__post_init__()
        self.critic_keys = tuple(self.critic_keys)
        if self.critic_keys:
            try:
                resolve_scales(self.critic_keys)  # every key needs a scale (guidedog.envs.flat)
            except ValueError as e:
                raise ConfigError(f"config key 'critic_keys': {e}") from None
        if self.recurrent and self.collector == "ray":
            raise ConfigError("config key 'recurrent': recurrent=lstm with collector=ray is not supported (use "
                              "collector=local, with num_workers for more processes)")


def transforms(cfg: PPOConfig, layout) -> list:
    """The shared env transforms; with ``critic_keys``, their flat vector as ``"critic_observation"``; with
    ``recurrent``, InitTracker and the LSTM state's primer after them, on every env of the run (training,
    evaluations, media, ``guidedog eval``), so the greedy policy too carries its state and starts each episode
    from zeros."""
    out = env_transforms(cfg, layout)
    if cfg.critic_keys:  # the critic's privileged vector, beside the observation (the policy never reads it)
        out.insert(1, FlatObservation(cfg.critic_keys, out_key=CRITIC_KEY))
    if cfg.recurrent:
        out += recurrent_transforms(cfg.recurrent_hidden)
    return out


def _model(cfg: PPOConfig, env):
    critic_key = CRITIC_KEY if cfg.critic_keys else None
    if not cfg.recurrent:
        return make_actor_critic(env, shared=tuple(cfg.shared), actor_hidden=tuple(cfg.actor_hidden),
                                 critic_hidden=tuple(cfg.critic_hidden), critic_key=critic_key)
    missing = [k for k in (*RECURRENT_KEYS, "is_init") if k not in env.observation_spec.keys()]
    if missing:
        raise ValueError(f"recurrent={cfg.recurrent}: the env lacks {', '.join(missing)}; build it with ppo's "
                         "transforms() (InitTracker and the recurrent state's primer)")
    return make_recurrent_actor_critic(env, shared=tuple(cfg.shared), hidden_size=cfg.recurrent_hidden,
                                       actor_hidden=tuple(cfg.actor_hidden), critic_hidden=tuple(cfg.critic_hidden),
                                       critic_key=critic_key)


def build(cfg: PPOConfig, env) -> OnPolicyParts:
    model = _model(cfg, env)
    actor, critic = model.get_policy_operator(), model.get_value_operator()
    if cfg.recurrent:  # no vmap (where the LSTM restarts depends on is_init's values), is_init copied onto "next"
        advantage = GAE.for_recurrent(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=critic, average_gae=False)
    else:
        advantage = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=critic, average_gae=False)
    trunk, actor_head, critic_head = trunk_and_heads(model)  # the updater runs the trunk once per minibatch
    loss = ClipPPOLoss(actor_head, critic_head, clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coef,
                       critic_coeff=cfg.critic_coef, normalize_advantage=cfg.normalize_advantage)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)

    def schedules(frames: int) -> dict:
        lr = linear(cfg.lr, cfg.lr_end, frames, cfg.total_frames)
        for group in optimizer.param_groups:
            group["lr"] = lr
        return {"lr": lr}

    return OnPolicyParts(
        policy=actor, greedy=actor, loss=loss, advantage=advantage, modules={"actor_critic": model},
        optimizer=optimizer, frames_per_batch=cfg.frames_per_batch, epochs=cfg.epochs,
        minibatch_size=cfg.minibatch_size, grad_clip=cfg.max_grad_norm, schedules=schedules,
        recurrent=bool(cfg.recurrent), trunk=trunk, minibatch_keys=_minibatch_keys(trunk, loss),
    )


def _minibatch_keys(trunk, loss: ClipPPOLoss) -> tuple:
    """What a minibatch step reads: the trunk's inputs, the loss's, and the keys it reads GAE's output from."""
    keys = [*trunk.in_keys, *loss.in_keys]
    keys += [getattr(loss.tensor_keys, name) for name in loss.tensor_keys.__dataclass_fields__]
    return tuple(dict.fromkeys(keys))


register(Algorithm("ppo", PPOConfig, build, transforms, "on_policy", "PPO with GAE on a shared actor-critic"))
