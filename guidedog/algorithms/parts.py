"""What an algorithm hands to a training loop: its policies, losses, optimisers and update settings."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import nn


@dataclass
class OffPolicyParts:
    """Parts for the off-policy loop (collect -> replay -> TD updates).

    ``replay_size=0`` learns from each collected batch directly, in collection order (online tabular
    Q-learning); otherwise transitions go to a replay buffer sampled ``updates_per_batch`` times per batch
    (after one update on the fresh batch itself when ``online_update``: tabular Q with replay, Dyna-style).
    ``schedules(frames)`` sets time-dependent values (epsilon, learning rate, alpha) and returns them for the
    records; ``exploration.step(n)`` is called with the frames of each batch when present. ``n_step`` (a
    :class:`~guidedog.collectors.n_step.NStepTransitions`) turns each batch into the n-step transitions it
    completes before the online update and the replay buffer see them.
    """

    policy: nn.Module
    greedy: nn.Module
    loss: nn.Module
    modules: dict[str, nn.Module]
    frames_per_batch: int
    optimizer: torch.optim.Optimizer | None = None
    target_updater: object | None = None
    exploration: nn.Module | None = None
    replay_size: int = 0
    batch_size: int = 256
    updates_per_batch: int = 1
    learning_starts: int = 0
    online_update: bool = False
    replay_keys: list | None = None  # store only these keys (sampling cost grows with the keys stored)
    grad_clip: float | None = 10.0
    schedules: Callable[[int], dict] | None = None
    extra_state: dict = field(default_factory=dict)
    n_step: object | None = None


@dataclass
class OnPolicyParts:
    """Parts for the on-policy loop (collect -> advantages -> epochs of minibatch updates).

    ``recurrent``: the policy and value nets hold a recurrent state (TorchRL's LSTMModule), so advantages and
    losses run in recurrent mode over whole time sequences, and minibatches are sub-envs' rows of the batch
    (``minibatch_size`` frames' worth of them, at least one), not shuffled single frames.

    ``trunk``: a module the updater runs on each minibatch before the loss, for a trunk the actor and critic
    share: the loss then holds only the heads, which read the trunk's output, so the trunk runs forward and
    backward once per gradient step instead of once for the actor and once for the critic (the same gradients).
    The optimiser must hold the trunk's parameters too; the loss does not.

    ``minibatch_keys``: the entries a minibatch update reads (the trunk's and the loss's inputs, the advantages);
    the updater keeps only those after computing the advantages, so each minibatch gathers a dozen entries
    instead of every one the env and its transforms wrote (None: all of them).
    """

    policy: nn.Module
    greedy: nn.Module
    loss: nn.Module
    advantage: nn.Module
    modules: dict[str, nn.Module]
    optimizer: torch.optim.Optimizer
    frames_per_batch: int
    epochs: int = 4
    minibatch_size: int = 256
    grad_clip: float | None = 0.5
    schedules: Callable[[int], dict] | None = None
    extra_state: dict = field(default_factory=dict)
    recurrent: bool = False
    trunk: nn.Module | None = None
    minibatch_keys: tuple | None = None
