"""Tabular Q-learning (the thesis's eq. 1) as a TorchRL loss, so it drops into the same training loop as DQN / PPO."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from guidedog.modules.qtable import QTable

__all__ = ["DUPLICATES", "TabularQLoss", "table_step"]

DUPLICATES = ("sequential", "mean", "sum")  # how a pair seen k times in one batch moves (TabularQLoss docstring)


@torch.no_grad()
def table_step(table: torch.Tensor, state: torch.Tensor, action: torch.Tensor, delta: torch.Tensor, alpha: float,
               duplicates: str = "sequential", visits: torch.Tensor | None = None) -> None:
    """``table[state, action] += alpha * delta`` in place, a pair seen ``k`` times in the batch moving by
    ``(1 - (1 - alpha)^k) * mean(delta)`` (``"sequential"``), ``alpha * mean(delta)`` (``"mean"``) or
    ``alpha * sum(delta)`` (``"sum"``): the semantics of :class:`TabularQLoss`, which calls it.

    With ``visits`` (the updates each pair has had so far, counted up in place) a pair's step size is at least
    ``1 / (n + 1)`` for its ``(n + 1)``-th update: ``k`` such updates of a pair seen ``n`` times before move it by
    ``k / (n + k)`` of the mean error (so its first updates set it to the mean of its targets), or by the
    schedule's step, whichever is larger."""
    index = (state, action)
    if duplicates == "sum" and visits is None:
        table.index_put_(index, alpha * delta, accumulate=True)
        return
    total = torch.zeros_like(table).index_put_(index, delta, accumulate=True)
    count = torch.zeros_like(table).index_put_(index, torch.ones_like(delta), accumulate=True)
    seen = count > 0
    k = count[seen]
    mean_delta = total[seen] / k
    if duplicates == "sum":
        step = alpha * k
    elif duplicates == "mean":
        step = torch.full_like(k, alpha)
    else:
        step = 1.0 - (1.0 - alpha) ** k
    if visits is not None:
        updates = torch.ones_like(k) if duplicates == "mean" else k  # "mean": the pair moves as if seen once
        step = torch.maximum(step, updates / (visits[seen] + updates))
        visits[seen] += updates
    table[seen] += step * mean_delta


class TabularQLoss(LossModule):
    """``Q(s,a) <- Q(s,a) + alpha * (r + gamma * (1 - terminated) * max_a' Q(s',a') - Q(s,a))``, applied in place.

    Call it like any TorchRL loss, ``loss(batch)``, on a batch of transitions of any batch shape (a collector batch,
    an ``env.rollout`` or a replay sample) with ``state``, ``action``, ``("next", "reward")``, ``("next", "state")``
    and ``("next", "terminated")`` (``("next", "done")`` if there is no ``terminated``). The update happens inside
    ``forward``: no gradient, no optimizer, no target network. Only ``terminated`` cuts the bootstrap, so a time-out
    (truncated) transition still bootstraps from ``max Q(s')``. A batch with a ``"gamma"`` entry (n-step
    transitions) bootstraps with each transition's own discount instead of ``gamma``. The returned ``"loss_td"``
    (mean squared TD error *before* the update) is detached, for logging only: do not call ``backward`` on it.

    The whole batch is one Jacobi-style step: every TD error is computed from the table as it was before the call.
    A pair ``(s, a)`` seen ``k`` times in the batch moves by (``duplicates=``):

    - ``"sequential"`` (default): ``(1 - (1 - alpha)^k) * mean(delta)``, exactly what ``k`` sequential eq. (1)
      updates give when the ``k`` targets are equal (deterministic transitions), and a convex step otherwise, so it
      never overshoots however many envs share a state (all of them do right after reset);
    - ``"mean"``: ``alpha * mean(delta)``, as if the pair were seen once;
    - ``"sum"``: ``alpha * sum(delta)`` (``index_put_(accumulate=True)``), the first-order sum of the ``k`` updates;
      it overshoots when ``k * alpha > 1``.

    ``alpha`` and ``gamma`` are plain attributes: assign them between calls to follow a schedule.

    ``visit_steps=True`` (the table made with ``visits=True``) floors each pair's step size at ``1 / (its updates
    + 1)``, a per-pair Robbins-Monro step: a pair first tried late in training, when the schedule's step is small,
    jumps to its target instead of creeping there from ``init`` (see :func:`table_step`).

    ``average_rate > 0`` (the table made with ``average=True``) moves the table's ``average`` buffer that far
    towards the table after every update: an exponential average of its iterates, for a greedy policy that holds
    (:class:`~guidedog.modules.QTableAverage`).

    Two operators of Bellemare et al. (2016, "Increasing the action gap: new operators for reinforcement
    learning") that keep the greedy policy of Q* but widen the gap between the best action's value and the
    others', so that the estimation noise of a table over aliased grid cells flips the argmax less often:

    - ``consistent=True``, the consistent Bellman operator: a transition that stays in its state (``s' == s``: a
      WAIT, a step into a wall, a move too short to leave the cell) bootstraps from ``Q(s, a)`` itself, not from
      ``max_a' Q(s, a')``, so an action that keeps the dog where it is is worth what repeating it is worth
      (``r / (1 - gamma)`` for a pure self-loop) and never borrows the value of leaving;
    - ``action_gap=beta`` (in ``[0, 1)``), advantage learning: the target is lowered by ``beta * (max_b Q(s, b) -
      Q(s, a))``, which multiplies every action gap by ``1 / (1 - beta)`` at the fixed point.

    Not both: on a self-loop the two together give a target of ``r - beta V(s) + (gamma + beta) Q(s, a)``, whose
    coefficient on ``Q(s, a)`` exceeds 1 and the table diverges (measured: NaN within 10k frames on `simple`).
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys (``loss.set_keys(state=...)``); ``reward``, ``done`` and ``terminated`` are read
        under ``"next"``; ``discount``, when the batch has it, is each transition's own bootstrap discount (an
        n-step transition's ``gamma ** n``, as :class:`~guidedog.collectors.n_step.NStepTransitions` writes it)."""

        state: NestedKey = "state"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        discount: NestedKey = "gamma"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, qtable: QTable, gamma: float = 0.99, alpha: float = 0.1, duplicates: str = "sequential",
                 visit_steps: bool = False, average_rate: float = 0.0, consistent: bool = False,
                 action_gap: float = 0.0):
        super().__init__()
        if not 0.0 <= action_gap < 1.0:
            raise ValueError(f"action_gap must be in [0, 1), got {action_gap}")
        if consistent and action_gap:
            raise ValueError("consistent and action_gap together do not converge: a self-loop's target then holds "
                             "(gamma + action_gap) * Q(s, a), more than Q(s, a) itself; use one of them")
        if duplicates not in DUPLICATES:
            raise ValueError(f"duplicates must be one of {DUPLICATES}, got {duplicates!r}")
        if visit_steps and qtable.visits is None:
            raise ValueError("visit_steps needs a table that counts its updates: QTable(..., visits=True)")
        if not 0.0 <= average_rate <= 1.0:
            raise ValueError(f"average_rate must be in [0, 1], got {average_rate}")
        if average_rate and qtable.average is None:
            raise ValueError("average_rate needs a table that keeps an average: QTable(..., average=True)")
        self.visit_steps = visit_steps
        self.consistent = consistent
        self.action_gap = action_gap
        self.average_rate = average_rate
        self.qtable = qtable
        self.gamma = gamma
        self.alpha = alpha
        self.duplicates = duplicates

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No value estimator: the keys are read directly."""

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.state, k.action, ("next", k.state), ("next", k.reward), ("next", k.terminated)]

    @property
    def out_keys(self) -> list[NestedKey]:
        return ["loss_td", "td_error_abs_mean"]

    def _flat(self, td: TensorDictBase, key: NestedKey) -> torch.Tensor:
        """The entry with the batch dims flattened and a trailing singleton (reward, flags) dropped."""
        value = td.get(key)
        if value.ndim == td.batch_dims + 1 and value.shape[-1] == 1:
            value = value.squeeze(-1)
        return value.reshape(-1, *value.shape[td.batch_dims:])

    def _actions(self, td: TensorDictBase) -> torch.Tensor:
        action = self._flat(td, self.tensor_keys.action)
        if action.ndim == 2:  # one-hot actions, e.g. from QValueModule with a OneHot spec
            action = action.argmax(-1)
        if action.is_floating_point():
            raise TypeError(f"TabularQLoss needs integer (or one-hot) actions, got dtype {action.dtype}")
        return action.long()

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        table = self.qtable.table
        state = self._flat(tensordict, k.state).long()
        next_state = self._flat(tensordict, ("next", k.state)).long()
        action = self._actions(tensordict)
        reward = self._flat(tensordict, ("next", k.reward)).to(table.dtype)
        next_td = tensordict.get("next")
        stop_key = k.terminated if k.terminated in next_td.keys(True) else k.done
        terminated = self._flat(tensordict, ("next", stop_key)).to(table.dtype)

        discount = (self._flat(tensordict, k.discount).to(table.dtype) if k.discount in tensordict.keys(True)
                    else self.gamma)
        next_values = table[next_state]
        bootstrap = next_values.max(-1).values
        if self.consistent:  # a transition that stays in its state bootstraps from the same action
            stayed = next_values.gather(-1, action.unsqueeze(-1)).squeeze(-1)
            bootstrap = torch.where(next_state == state, stayed, bootstrap)
        target = reward + discount * (1.0 - terminated) * bootstrap
        taken = table[state, action]
        if self.action_gap:  # the state's whole row only when the gap to its best is needed
            target = target - self.action_gap * (table[state].max(-1).values - taken)
        delta = target - taken

        table_step(table, state, action, delta, self.alpha, self.duplicates,
                   self.qtable.visits if self.visit_steps else None)
        if self.average_rate:
            self.qtable.average.lerp_(table, self.average_rate)

        return TensorDict(
            {"loss_td": delta.pow(2).mean(), "td_error_abs_mean": delta.abs().mean()},
            batch_size=[],
        )
