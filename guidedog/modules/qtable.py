"""A Q-table as a TensorDict module, so tabular Q-learning reuses TorchRL's Q-value / exploration modules."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = ["QTable", "QTableAverage"]


class QTable(TensorDictModuleBase):
    """A ``(num_states, num_actions)`` table read like a Q-network: ``td[out_key] = table[td[in_key]]``.

    It writes ``"action_value"`` just as a DQN network does, so ``TensorDictSequential(QTable(...),
    QValueModule(spec=env.action_spec_unbatched))`` followed by ``EGreedyModule(env.action_spec)`` is an
    epsilon-greedy tabular policy with no tabular-specific code. (With a batched env, ``QValueModule`` needs the
    *unbatched* spec, or ``env.full_action_spec``: it reads a bare ``(N,)`` spec's shape as a per-sample shape and
    raises. ``EGreedyModule`` and ``DQNLoss(action_space=...)`` accept either.)

    The table is a *buffer*, not a parameter: it is saved in ``state_dict`` and moved by
    ``.to()``, but no optimizer or target-network updater touches it (:class:`~guidedog.objectives.TabularQLoss`
    writes it in place). ``visits=True`` adds a second buffer, ``visits``: how many updates each entry has had,
    which the loss's ``visit_steps`` reads (a table saved without it loads with zero counts). ``average=True`` adds
    ``average``: an exponential average of the table's iterates, which the loss's ``average_rate`` keeps and
    :class:`QTableAverage` reads (a table saved without it loads with the average equal to the table).

    The state must be an integer tensor with the tensordict's batch shape (``(N,)`` from
    :class:`~guidedog.envs.GridDiscretisation`); a trailing singleton dimension is squeezed. Any batch shape works
    (``[N]``, ``[N, T]``, ...); the output has shape ``(*batch, num_actions)``.
    """

    def __init__(
        self,
        num_states: int,
        num_actions: int,
        init: float = 0.0,
        in_key: NestedKey = "state",
        out_key: NestedKey = "action_value",
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        visits: bool = False,
        average: bool = False,
    ):
        if num_states < 1 or num_actions < 1:
            raise ValueError(f"QTable needs num_states >= 1 and num_actions >= 1, got {num_states}, {num_actions}")
        super().__init__()
        self.in_keys = [in_key]
        self.out_keys = [out_key]
        self.register_buffer("table", torch.full((num_states, num_actions), float(init), dtype=dtype, device=device))
        self.register_buffer("visits", torch.zeros_like(self.table) if visits else None)
        self.register_buffer("average", self.table.clone() if average else None)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        if self.visits is not None and prefix + "visits" not in state_dict:  # saved before counts existed
            state_dict = {**state_dict, prefix + "visits": torch.zeros_like(self.visits)}
        if self.average is not None and prefix + "average" not in state_dict and prefix + "table" in state_dict:
            state_dict = {**state_dict, prefix + "average": state_dict[prefix + "table"].clone()}  # saved before
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def num_states(self) -> int:
        return self.table.shape[0]

    @property
    def num_actions(self) -> int:
        return self.table.shape[1]

    def _index(self, tensordict: TensorDictBase) -> torch.Tensor:
        state = tensordict.get(self.in_keys[0])
        if state.is_floating_point() or state.dtype == torch.bool:
            raise TypeError(f"QTable needs integer states under {self.in_keys[0]!r}, got dtype {state.dtype}")
        if state.ndim == tensordict.batch_dims + 1 and state.shape[-1] == 1:
            state = state.squeeze(-1)
        return state.to(self.table.device)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.table[self._index(tensordict)])
        return tensordict

    @torch.no_grad()
    def init_from(self, values: torch.Tensor | np.ndarray | Sequence) -> QTable:
        """Overwrite the table, e.g. with an optimistic or A*-distance-based prior.

        ``values`` has shape ``(num_states, num_actions)``, or ``(num_states,)`` to give every action of a state the
        same value. Returns ``self`` so it chains after the constructor.
        """
        values = torch.as_tensor(np.asarray(values) if not isinstance(values, torch.Tensor) else values)
        if values.ndim == 1:
            values = values.unsqueeze(-1).expand(-1, self.num_actions)
        if values.shape != self.table.shape:
            raise ValueError(f"init_from expects shape {tuple(self.table.shape)} or ({self.num_states},), "
                             f"got {tuple(values.shape)}")
        self.table.copy_(values.to(self.table))
        return self

    def extra_repr(self) -> str:
        return (f"num_states={self.num_states}, num_actions={self.num_actions}, "
                f"in_keys={self.in_keys}, out_keys={self.out_keys}")


class QTableAverage(TensorDictModuleBase):
    """Reads a :class:`QTable`'s ``average`` buffer the way the table reads its values: ``td[out_key] =
    average[td[in_key]]`` (same keys as the table).

    Why: a greedy table policy flips between evaluations a few thousand frames apart, each noisy late update able
    to swap a near-tie argmax (docs/results.md). The average of the late iterates (Polyak-Ruppert averaging)
    moves slowly, so the policy it gives holds; exploration keeps acting on the live table, which learns.
    """

    def __init__(self, qtable: QTable):
        if qtable.average is None:
            raise ValueError("QTableAverage needs a table that keeps an average: QTable(..., average=True)")
        super().__init__()
        self.qtable = qtable
        self.in_keys = list(qtable.in_keys)
        self.out_keys = list(qtable.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.qtable.average[self.qtable._index(tensordict)])
        return tensordict
