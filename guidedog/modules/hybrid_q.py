"""Hybrid Q-values: a Q-table over the grid state plus a small neural residual over the flat observation.

``Q(s, a) = Q_table[grid state, a] + f_theta(observation)[a]``. The table gives tabular Q-learning's fast,
local credit assignment; the residual sees what the grid state cannot (the LiDAR returns of moving pedestrians,
the exact pose inside a cell). The residual's last layer starts at zero, so a fresh :class:`HybridQ` is exactly
its table.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

from guidedog.envs.gait import BASIC_MACROS
from guidedog.modules.qtable import QTable

__all__ = ["BoundedResidual", "HybridQ", "SelectFeatures", "distance_prior", "make_residual"]


class BoundedResidual(nn.Module):
    """``bound * tanh(net(x) / bound)``: the identity near zero, never beyond ``+-bound``.

    Why: table and network chase the same TD target, and an unbounded network, which generalises across
    states, soon carries the whole value (measured: |residual| about 9 against Q about 10), which makes the agent
    a DQN with a table attached. Bounded, the table must carry the value and the network can only correct it
    locally by up to ``bound``, which is enough to flip WAIT against FORWARD where a pedestrian is ahead.
    """

    def __init__(self, net: nn.Module, bound: float):
        super().__init__()
        if not bound > 0:
            raise ValueError(f"bound must be > 0, got {bound}")
        self.net, self.bound = net, float(bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.bound * torch.tanh(self.net(x) / self.bound)


class SelectFeatures(nn.Module):
    """``x[..., indices]``: the residual's view of the flat observation.

    Why: a residual that sees the GPS and heading can learn a value per place, which is the table's job (and a
    per-place bias is what flips argmaxes the table had right). Fed only the local senses (LiDAR, velocity, gyro,
    upright, the collision bit) it can only learn what holds across places: "something is close ahead".
    """

    def __init__(self, indices: Sequence[int]):
        super().__init__()
        indices = torch.as_tensor(list(indices), dtype=torch.long)
        if indices.ndim != 1 or indices.numel() == 0:
            raise ValueError("SelectFeatures needs a non-empty 1-D list of feature indices")
        self.register_buffer("indices", indices)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.index_select(-1, self.indices)

    def extra_repr(self) -> str:
        return f"features={self.indices.numel()}"


def make_residual(observation_size: int, num_actions: int, hidden: Sequence[int] = (64, 64),
                  activation: type[nn.Module] = nn.ReLU, bound: float = 0.0,
                  features: Sequence[int] | None = None) -> nn.Module:
    """An MLP ``observation_size -> hidden... -> num_actions`` whose last layer (weight and bias) is zero, wrapped
    in :class:`BoundedResidual` when ``bound > 0``; with ``features`` it reads only those observation indices
    (:class:`SelectFeatures`)."""
    if features is not None:
        bad = [i for i in features if not 0 <= int(i) < int(observation_size)]
        if bad:
            raise ValueError(f"feature indices {bad} are outside the observation's {observation_size} entries")
    in_features = len(features) if features is not None else int(observation_size)
    mlp = MLP(in_features=in_features, out_features=int(num_actions), num_cells=list(hidden),
              activation_class=activation)
    last = [m for m in mlp.modules() if isinstance(m, nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
    net: nn.Module = mlp if features is None else nn.Sequential(SelectFeatures(features), mlp)
    return BoundedResidual(net, bound) if bound > 0 else net


class HybridQ(TensorDictModuleBase):
    """``td["action_value"] = table[td["state"]] + residual(td["observation"])``, shape ``(*batch, num_actions)``.

    It writes ``"action_value"`` like a Q-network, so ``TensorDictSequential(HybridQ(...),
    QValueModule(spec=env.action_spec_unbatched))`` then ``EGreedyModule(env.action_spec)`` is its epsilon-greedy
    policy. ``qtable`` (a :class:`~guidedog.modules.QTable`, its values a buffer that no optimiser touches) and
    ``residual`` (a plain ``nn.Module`` on the observation, the only parameters) are exposed for the loss, the
    optimiser and checkpoints; :meth:`table_values` and :meth:`residual_values` give the two terms separately.
    """

    def __init__(
        self,
        num_states: int,
        observation_size: int,
        num_actions: int = BASIC_MACROS,
        hidden: Sequence[int] = (64, 64),
        init: float = 0.0,
        residual: nn.Module | None = None,
        residual_bound: float = 0.0,
        features: Sequence[int] | None = None,
        state_key: NestedKey = "state",
        observation_key: NestedKey = "observation",
        out_key: NestedKey = "action_value",
    ):
        super().__init__()
        self.qtable = QTable(num_states, num_actions, init=init, in_key=state_key, out_key=out_key)
        self.residual = residual if residual is not None else make_residual(observation_size, num_actions, hidden,
                                                                              bound=residual_bound, features=features)
        self.in_keys = [state_key, observation_key]
        self.out_keys = [out_key]

    @property
    def table(self) -> torch.Tensor:
        """The ``(num_states, num_actions)`` table (a buffer, written in place by the loss)."""
        return self.qtable.table

    @property
    def num_states(self) -> int:
        return self.qtable.num_states

    @property
    def num_actions(self) -> int:
        return self.qtable.num_actions

    def table_values(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The tabular term ``table[state]``, ``(*batch, num_actions)``."""
        return self.table[self.qtable._index(tensordict)]

    def residual_values(self, tensordict: TensorDictBase, network: nn.Module | None = None) -> torch.Tensor:
        """The residual term ``f(observation)``, from ``network`` (e.g. a target copy) or the online one."""
        obs = tensordict.get(self.in_keys[1])
        return (network if network is not None else self.residual)(obs.to(self.table.dtype))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.table_values(tensordict) + self.residual_values(tensordict))
        return tensordict

    def init_table_from(self, values: torch.Tensor | np.ndarray | Sequence) -> HybridQ:
        """Overwrite the table (``(num_states, num_actions)`` or ``(num_states,)``), e.g. with a prior."""
        self.qtable.init_from(values)
        return self

    def extra_repr(self) -> str:
        return f"num_states={self.num_states}, num_actions={self.num_actions}, in_keys={self.in_keys}"


def distance_prior(layout, grid, scale: float = 1.0) -> torch.Tensor:
    """``-scale * geodesic distance (m)`` to the goal of each grid state's cell: ``(grid.num_states,)`` float32.

    The distance is the layout's BFS (= A* route length) distance map in cells times the cell size, so the goal
    cell gets 0 and every other state is lower the farther it is. All heading bins of a cell share the value.
    Walls (unreachable, ``inf`` in the map) get the farthest free cell's value. As a Q initialisation this is a
    potential-based prior (Wiewiora, 2003: initialising Q with a potential equals shaping with it), so it speeds
    up learning without changing the optimal policy.
    """
    distance = np.asarray(layout.distance_map, dtype=np.float64)
    finite = np.isfinite(distance)
    distance = np.where(finite, distance, distance[finite].max() if finite.any() else 0.0) * layout.cell_size
    factor = grid.shape[0] // layout.shape[0]  # a grid may split each maze cell (GridDiscretisation subdivisions)
    if grid.shape != (layout.shape[0] * factor, layout.shape[1] * factor):
        raise ValueError(f"grid shape {grid.shape} is not the layout's {layout.shape} split evenly")
    cell, _ = grid.decode(torch.arange(grid.num_states))
    metres = torch.as_tensor(distance)[cell[..., 0] // factor, cell[..., 1] // factor]
    return (-float(scale) * metres).to(torch.float32)
