"""A recurrent PPO actor-critic: MLP encoder -> LSTM -> categorical actor and state-value critic.

Why: a ``map_free`` agent (issue 15) sees LiDAR, the egocentric goal vector and its own motion, never where it is;
a memory of what it passed lets it tell two corridors that look alike apart. The LSTM is TorchRL's
:class:`~torchrl.modules.LSTMModule` (as :class:`~guidedog.modules.sequence_lstm.SequenceLSTMModule`, which runs
it over the update's rows faster and to the same result), so the env carries its state:
:func:`recurrent_transforms` gives the env an
:class:`~torchrl.envs.InitTracker` (``"is_init"``, true on an episode's first step, where the module zeroes the
state) and a :class:`~torchrl.envs.TensorDictPrimer` for the state keys (zeros at every reset, carried from step to
step through ``("next", key)``). Collection runs it one step at a time; the update runs it over whole
sequences inside :func:`torchrl.modules.set_recurrent_mode`, starting each row from the state stored at its first
step and restarting at every ``is_init`` inside it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs import InitTracker, TensorDictPrimer
from torchrl.modules import ActorValueOperator, LSTMModule

from guidedog.modules.networks import (
    AC_ACTOR_HIDDEN,
    AC_CRITIC_HIDDEN,
    AC_SHARED,
    _sizes,
    critic_input,
    shared_trunk,
    with_heads,
)
from guidedog.modules.sequence_lstm import SequenceLSTMModule

__all__ = ["LSTM_HIDDEN", "RECURRENT_KEYS", "lstm_of", "make_recurrent_actor_critic", "recurrent_transforms"]

LSTM_HIDDEN = 128
RECURRENT_KEYS = ("recurrent_state_h", "recurrent_state_c")  # LSTMModule's defaults: hidden and cell state


def recurrent_transforms(hidden_size: int = LSTM_HIDDEN, num_layers: int = 1,
                         keys: Sequence[str] = RECURRENT_KEYS) -> list:
    """[InitTracker, TensorDictPrimer] for an env a one-layer :func:`make_recurrent_actor_critic` of ``hidden_size``
    acts in: the same specs ``LSTMModule.make_tensordict_primer()`` makes, available before the module exists (an
    algorithm's env transforms are built before its networks, from the env's specs)."""
    h, c = keys
    spec = Unbounded(shape=(num_layers, hidden_size), dtype=torch.float32)
    return [InitTracker(), TensorDictPrimer({h: spec.clone(), c: spec.clone()}, expand_specs=True)]


def lstm_of(module: nn.Module) -> LSTMModule:
    """The (single) LSTMModule inside ``module``."""
    found = [m for m in module.modules() if isinstance(m, LSTMModule)]
    if len(found) != 1:
        raise ValueError(f"expected one LSTMModule, found {len(found)}")
    return found[0]


def make_recurrent_actor_critic(
    observation_size,
    num_actions: int | None = None,
    shared: Sequence[int] = AC_SHARED,
    hidden_size: int = LSTM_HIDDEN,
    actor_hidden: Sequence[int] = AC_ACTOR_HIDDEN,
    critic_hidden: Sequence[int] = AC_CRITIC_HIDDEN,
    in_key: NestedKey = "observation",
    hidden_key: NestedKey = "hidden",
    activation: type[nn.Module] = nn.Tanh,
    keys: Sequence[str] = RECURRENT_KEYS,
    critic_key: NestedKey | None = None,
) -> ActorValueOperator:
    """:func:`~guidedog.modules.networks.make_actor_critic` with an LSTM of ``hidden_size`` after the shared trunk:
    ``observation -> MLP(shared) -> LSTM -> hidden``, then the actor head (``"logits"``, an int64 ``"action"``,
    ``"action_log_prob"``) and the critic head (``"state_value"``), both reading the LSTM's output, so the state
    is shared and one primer serves both. The common part reads ``keys`` and ``"is_init"`` and writes
    ``("next", key)``; the env needs :func:`recurrent_transforms` of the same ``hidden_size``. An empty ``shared``
    feeds the observation to the LSTM directly. ``critic_key``: the critic head also reads that key (privileged
    state beside the LSTM's output; :func:`~guidedog.modules.networks.with_heads`)."""
    obs_size, num_actions = _sizes(observation_size, in_key, num_actions)
    trunk, trunk_size = shared_trunk(obs_size, shared, activation)
    h, c = keys
    lstm = SequenceLSTMModule(input_size=trunk_size, hidden_size=hidden_size, in_keys=["embedding", h, c],
                      out_keys=[hidden_key, ("next", h), ("next", c)])
    common = TensorDictSequential(TensorDictModule(trunk, in_keys=[in_key], out_keys=["embedding"]), lstm)

    return with_heads(common, hidden_size, num_actions, actor_hidden, critic_hidden, hidden_key, activation,
                      critic_input(observation_size, critic_key))
