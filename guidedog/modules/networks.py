"""The thesis's networks as TorchRL modules: the DQN Q-network and the PPO shared-trunk actor-critic.

Default sizes reproduce the thesis's parameter counts exactly for a 33-dim observation (which is what its
counts imply): Q-network 33 -> 256 -> 512 -> 256 -> 4 has 272,644 parameters, and the actor-critic
33 -> [256] -> {actor 512 -> 4, critic 512 -> 1} has 274,437. On this toolkit's default 50-dim observation
the same layer sizes give:

- :func:`make_q_network`: 50*256+256 + 256*512+512 + 512*256+256 + 256*4+4 = **276,996** (+1.6 %);
- :func:`make_actor_critic`: trunk 13,056 + actor 133,636 + critic 132,097 = **278,789** (+1.6 %).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import MLP, ActorValueOperator, ProbabilisticActor, ValueOperator

from guidedog.envs.gait import BASIC_MACROS

__all__ = ["AC_ACTOR_HIDDEN", "AC_CRITIC_HIDDEN", "AC_SHARED", "DQN_HIDDEN", "count_parameters", "critic_input",
           "make_actor_critic", "make_q_network"]

DQN_HIDDEN = (256, 512, 256)
AC_SHARED = (256,)
AC_ACTOR_HIDDEN = (512,)
AC_CRITIC_HIDDEN = (512,)


def count_parameters(module: nn.Module, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters, each shared tensor counted once (``parameters()`` de-duplicates)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def _sizes(source, in_key: NestedKey, num_actions: int | None) -> tuple[int, int]:
    """(observation size, number of actions) from an int or from an env's specs."""
    if isinstance(source, int):
        return source, BASIC_MACROS if num_actions is None else num_actions
    obs_spec = source.observation_spec[in_key]
    obs_size = int(obs_spec.shape[-1])
    if num_actions is None:
        action_spec = source.action_spec
        n = getattr(action_spec, "n", None)
        if n is None:
            raise TypeError(f"cannot read a number of actions from {type(action_spec).__name__}; pass num_actions")
        num_actions = int(n)
    return obs_size, num_actions


def make_q_network(
    observation_size,
    num_actions: int | None = None,
    hidden: Sequence[int] = DQN_HIDDEN,
    in_key: NestedKey = "observation",
    out_key: NestedKey = "action_value",
    activation: type[nn.Module] = nn.ReLU,
) -> TensorDictModule:
    """An MLP Q-network ``in_key -> out_key`` (``(*batch, num_actions)``), the thesis's 3-hidden-layer DQN by default.

    ``observation_size`` is an int or an env (its ``observation_spec[in_key]`` and ``action_spec.n`` are read;
    ``num_actions`` defaults to the env's, or the 4 basic macros). Append ``QValueModule`` for the greedy action and
    pass the pair to ``DQNLoss``. Defaults: 276,996 parameters on the 50-dim observation (272,644 at 33 inputs, the
    thesis).
    """
    obs_size, num_actions = _sizes(observation_size, in_key, num_actions)
    mlp = MLP(in_features=obs_size, out_features=num_actions, num_cells=list(hidden), activation_class=activation)
    return TensorDictModule(mlp, in_keys=[in_key], out_keys=[out_key])


def make_actor_critic(
    observation_size,
    num_actions: int | None = None,
    shared: Sequence[int] = AC_SHARED,
    actor_hidden: Sequence[int] = AC_ACTOR_HIDDEN,
    critic_hidden: Sequence[int] = AC_CRITIC_HIDDEN,
    in_key: NestedKey = "observation",
    hidden_key: NestedKey = "hidden",
    activation: type[nn.Module] = nn.Tanh,
    critic_key: NestedKey | None = None,
) -> ActorValueOperator:
    """The thesis's PPO network: a shared trunk, a categorical actor head and a state-value critic head.

    The result is an ``ActorValueOperator``: ``get_policy_operator()`` is the actor (a ``ProbabilisticActor``
    writing ``"logits"``, an int64 ``"action"`` in ``[0, num_actions)`` and, being built with
    ``return_log_prob=True``, its log-probability under ``"action_log_prob"``, the tensordict 0.15 default key),
    ``get_value_operator()`` the critic writing ``"state_value"`` ``(*batch, 1)``. Give both to
    ``ClipPPOLoss(actor, critic)``; it reads the log-prob key from the actor. Tanh activations (CleanRL's PPO, which
    the thesis follows). Defaults: 278,789 parameters on the 50-dim observation (274,437 at 33 inputs, the thesis).
    ``critic_key``: the critic head also reads that key (:func:`with_heads`; the asymmetric actor-critic).
    """
    obs_size, num_actions = _sizes(observation_size, in_key, num_actions)
    trunk, trunk_size = shared_trunk(obs_size, shared, activation)
    common = TensorDictModule(trunk, in_keys=[in_key], out_keys=[hidden_key])
    return with_heads(common, trunk_size, num_actions, actor_hidden, critic_hidden, hidden_key, activation,
                      critic_input(observation_size, critic_key))


def critic_input(source, critic_key: NestedKey | None) -> tuple[NestedKey, int] | None:
    """``(critic_key, its size)`` read from an env's observation spec (``source``), or ``None`` without a key; an
    int ``source`` (no spec to read) cannot size it."""
    if critic_key is None:
        return None
    if isinstance(source, int):
        raise TypeError(f"critic_key={critic_key!r} needs an env (its observation spec sizes the key), not an int")
    if critic_key not in source.observation_spec.keys(True):
        raise KeyError(f"the critic's key {critic_key!r} is not in the env's observation spec")
    return critic_key, int(source.observation_spec[critic_key].shape[-1])


def trunk_and_heads(model: ActorValueOperator) -> tuple[TensorDictModule, TensorDictModule, TensorDictModule]:
    """An actor-critic's shared trunk, actor head and critic head. ``ClipPPOLoss(actor_head, critic_head)`` with
    the trunk run on each minibatch first (``OnPolicyParts.trunk``) takes the same gradients as
    ``ClipPPOLoss(model.get_policy_operator(), model.get_value_operator())``, which runs the trunk twice."""
    return model.module[0], model.get_policy_head(), model.get_value_head()


def shared_trunk(obs_size: int, shared: Sequence[int], activation: type[nn.Module]) -> tuple[nn.Module, int]:
    """The actor-critic's shared MLP (activated last layer) and its output size; no layers: the identity."""
    shared = list(shared)
    if not shared:
        return nn.Identity(), obs_size
    return MLP(in_features=obs_size, out_features=shared[-1], num_cells=shared[:-1], activation_class=activation,
               activate_last_layer=True), shared[-1]


def with_heads(common, size: int, num_actions: int, actor_hidden: Sequence[int], critic_hidden: Sequence[int],
               hidden_key: NestedKey, activation: type[nn.Module],
               critic_extra: tuple[NestedKey, int] | None = None) -> ActorValueOperator:
    """``common`` (writing ``hidden_key``, ``size`` wide) with a Categorical actor head and a state-value critic
    head on it (the actor's parameters made first, then the critic's).

    ``critic_extra`` ``(key, width)``: the critic head reads that key beside ``hidden_key`` (concatenated), the
    actor never does. Why: an asymmetric actor-critic (Pinto et al. 2018) gives the value function privileged
    state a policy must not see (the geodesic distance to the goal for a ``map_free`` dog); only the critic's
    training uses it, so the deployed policy stays map-free while its advantages are less noisy."""
    actor_mlp = MLP(in_features=size, out_features=num_actions, num_cells=list(actor_hidden),
                    activation_class=activation)
    actor = ProbabilisticActor(
        TensorDictModule(actor_mlp, in_keys=[hidden_key], out_keys=["logits"]),
        in_keys=["logits"],
        out_keys=["action"],
        spec=Categorical(num_actions, dtype=torch.int64),
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
    )
    extra_key, extra_size = critic_extra if critic_extra is not None else (None, 0)
    critic = ValueOperator(  # TorchRL's MLP concatenates several inputs along the last axis
        MLP(in_features=size + extra_size, out_features=1, num_cells=list(critic_hidden), activation_class=activation),
        in_keys=[hidden_key] if extra_key is None else [hidden_key, extra_key],
    )
    return ActorValueOperator(common, actor, critic)
