"""The macros the robot chose last, observed as one-hot vectors, restarted at every episode start.

Why: a lost ``map_free`` dog (issue 15) dithers: against a wall its greedy policy turns left, left, right, right,
... for the rest of the episode. Its observation after a turn tells it where it faces, not which way it just
turned, so a cycle of turns looks to it like a sequence of fresh decisions. Recurrent agents are commonly given
their previous action beside the observation for this reason (R2D2, Kapturowski et al. 2019; "Never give up",
Badia et al. 2020); a feed-forward policy gains a short memory of its own choices the same way.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform

from guidedog.envs.transforms._common import register_state, require, reset_mask


class RecentActions(Transform):
    """``out_key`` = the one-hot macros of the last ``steps`` steps, newest first (``steps * num_actions``
    entries; zeros before the episode's first macros). ``num_actions``: the size of the env's ``Categorical``
    action; ``None`` reads it from the parent env's action spec.

    The vector is both an observation and the transform's state (registered in the state spec, as
    :class:`~guidedog.envs.transforms.VisitMemory`'s counts are): a step shifts it by one macro, and ``_reset``
    zeroes only the sub-envs in the "_reset" mask, so partial resets and collectors need no hidden state.
    The action may be a macro index (``(*B,)`` integers) or a one-hot ``(*B, num_actions)``.
    """

    def __init__(self, steps: int = 1, num_actions: int | None = None, *, action_key: NestedKey = "action",
                 out_key: NestedKey = "recent_actions", reset_key: NestedKey = "_reset"):
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        if num_actions is not None and num_actions < 1:
            raise ValueError(f"num_actions must be >= 1, got {num_actions}")
        super().__init__(in_keys=[action_key], out_keys=[out_key])
        self.steps, self._num_actions = int(steps), num_actions
        self.action_key, self.out_key, self.reset_key = action_key, out_key, reset_key

    @property
    def num_actions(self) -> int:
        if self._num_actions is None:
            parent = self.parent
            if parent is None:
                raise RuntimeError("RecentActions needs num_actions when it is not inside a TransformedEnv")
            spec = parent.full_action_spec[self.action_key]
            space = getattr(spec, "space", None)
            if not hasattr(space, "n"):
                raise TypeError(f"RecentActions needs a Categorical or OneHot action; the env's "
                                f"{self.action_key!r} spec is {type(spec).__name__}")
            self._num_actions = int(space.n)
        return self._num_actions

    def _one_hot(self, action: torch.Tensor, batch: torch.Size) -> torch.Tensor:
        a = self.num_actions
        if action.shape == (*batch, a):
            return action.to(torch.float32)  # already one-hot
        if action.is_floating_point() or action.shape != batch:
            raise ValueError(f"RecentActions: {self.action_key!r} must be macro indices of shape {tuple(batch)} "
                             f"or one-hot of shape {(*batch, a)}, got {tuple(action.shape)} {action.dtype}")
        if ((action < 0) | (action >= a)).any():
            raise ValueError(f"RecentActions: a macro index outside [0, {a}) in {self.action_key!r}")
        return torch.nn.functional.one_hot(action.long(), a).to(torch.float32)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        fresh = torch.zeros(*batch, self.steps * self.num_actions, dtype=torch.float32,
                            device=tensordict_reset.device)
        previous = None if tensordict is None else tensordict.get(self.out_key, None)
        if previous is not None:  # only the sub-envs in the "_reset" mask start again
            mask = reset_mask(tensordict, self.reset_key, torch.Size((*batch, 1))).to(previous.device)
            fresh = torch.where(mask, fresh, previous.to(torch.float32))
        tensordict_reset.set(self.out_key, fresh)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        batch = next_tensordict.batch_size
        previous = require(tensordict, self.out_key, self, "pre-step tensordict").to(torch.float32)
        newest = self._one_hot(require(tensordict, self.action_key, self, "pre-step tensordict"), batch)
        shifted = torch.cat([newest.to(previous.device), previous[..., : -self.num_actions]], dim=-1)
        next_tensordict.set(self.out_key, shifted)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError("RecentActions accumulates along an episode inside env.step/reset; read the "
                                  f"{self.out_key!r} entries of the collected data instead")

    def _spec(self, batch: torch.Size, device) -> Bounded:
        return Bounded(0.0, 1.0, shape=(*batch, self.steps * self.num_actions), dtype=torch.float32, device=device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.out_key] = self._spec(observation_spec.shape, observation_spec.device)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        return register_state(input_spec, {self.out_key: self._spec(input_spec.shape, input_spec.device)})

    def __repr__(self) -> str:
        return f"{type(self).__name__}(steps={self.steps}, num_actions={self._num_actions})"
