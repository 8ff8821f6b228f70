"""Hybrid Q-learning as a TorchRL loss: one TD target trains a Q-table (in place) and a neural residual (by gradient).

With ``Q(s, a) = T[s, a] + f_theta(o)[a]`` (:class:`~guidedog.modules.hybrid_q.HybridQ`)::

    y     = r + gamma * (1 - terminated) * max_a' (T[s', a'] + f_target(o')[a'])
    delta = y - Q(s, a)
    T[s, a]  <- T[s, a] + alpha * delta                  (in place, no gradient: eq. (1) on the combined Q)
    loss_residual = huber(y - (T[s, a].detach() + f_theta(o)[a]))      (gradient w.r.t. theta only)

Both terms see the same TD error, computed before either moves (a Jacobi-style step, like TabularQLoss).

``coupling="decoupled"`` instead makes the table plain tabular Q-learning and the residual a regression onto what
the table leaves over::

    y     = r + gamma * (1 - terminated) * max_a' T[s', a']
    T[s, a]  <- T[s, a] + alpha * (y - T[s, a])                          (exactly TabularQLoss)
    loss_residual = huber(f_theta(o)[a] - (y - T[s, a]))

so the table converges to the mean target of its state and the residual to the deviation from that mean that the
observation explains (a pedestrian ahead or not), with a fixed regression target (no bootstrap through the
network, so no target copy). The table never bends to make room for the network, which can therefore not take
over the value.

``coupling="advantage"`` keeps that table and regresses the residual onto the sampled advantage instead::

    loss_residual = huber(f_theta(o)[a] - (y - max_b T[s, b]))

so ``f_theta(o)[a]`` estimates, from the local senses alone, how much worse than the table's best action ``a``
is (about ``-step_cost`` for WAIT in open space, a collision's cost for FORWARD with someone ahead). Added to the
table it changes nothing where the table's best action is clearly best and breaks the table's near-ties the way
the observation says: those near-ties are where a greedy table stalls.

``next_action="hybrid"`` (with ``decoupled`` or ``advantage``) selects the bootstrap action with the hybrid Q and
evaluates it with the table, as Double DQN selects with one network and evaluates with another::

    y     = r + gamma * (1 - terminated) * T[s', argmax_a' (T[s', a'] + f_theta(o')[a'])]

Why: with ``max_a' T[s', a']`` the table values the table's own greedy policy, not the policy the agent follows.
Where the residual makes the agent WAIT in front of a wall, the table still believes the next step will move, so
WAIT keeps costing only one step and nothing ever ends the stall. Evaluating the hybrid's own choice, a stall's
WAIT bootstraps from WAIT again, its value falls towards ``-step_cost / (1 - gamma)`` and the table overrules
the residual there. With a zero residual it is exactly ``max_a' T[s', a']``.

``action_gap=beta``, advantage learning (Bellemare et al. 2016, as :class:`TabularQLoss` applies it): the target
is lowered by ``beta * (max_b Q(s, b) - Q(s, a))`` before either term fits it, ``Q`` the value the target is for:
the hybrid ``T + f_theta`` with ``joint``, the table with ``decoupled`` and ``advantage``. With a zero residual it is
exactly tabular Q-learning with that operator.

Why the target uses the *live table* but a *target copy of the residual* (``delay_residual``): the table is the
tabular learner, and tabular Q-learning bootstraps from the current table (a lagged table would only slow the
fast credit assignment the hybrid keeps it for); the residual is a function approximator bootstrapping on itself,
the "deadly triad" case a slowly moving (Polyak-averaged) target copy stabilises, as in DQN. The copy is TorchRL's
target parameters (``target_residual_params``), so TorchRL's ``SoftUpdate(loss, tau=...)`` moves it;
``delay_residual=False`` bootstraps from the online residual instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from guidedog.modules.hybrid_q import HybridQ
from guidedog.objectives.tabular_q import DUPLICATES, table_step

__all__ = ["HybridQLoss", "table_step"]

_COUPLINGS = ("joint", "decoupled", "advantage")
_NEXT_ACTIONS = ("table", "hybrid")


class HybridQLoss(LossModule):
    """The hybrid TD update (module docstring). Call it on a batch of transitions of any batch shape with
    ``state``, ``observation``, ``action``, ``("next", "reward")``, ``("next", "state")``,
    ``("next", "observation")`` and ``("next", "terminated")`` (``("next", "done")`` if there is none).

    ``forward`` moves the table in place and returns ``"loss_residual"`` (requires grad: backpropagate it into
    ``module.residual`` with an optimiser), plus, detached, ``"loss_td"`` (mean squared TD error),
    ``"td_error_abs_mean"`` and ``"residual_abs_mean"`` (mean ``|f_theta(o)[a]|``: how much the network adds).
    Only ``terminated`` cuts the bootstrap (a time-out still bootstraps).

    ``delay_residual``: bootstrap from a target copy of the residual, TorchRL-style target parameters
    (``target_residual_params``) that ``torchrl.objectives.SoftUpdate(loss, tau=...)`` moves towards the online
    residual (call its ``step()`` after each optimiser step; the off-policy loop does through
    ``target_updater.step()``); ``False`` uses the online residual in the target. ``alpha``, ``gamma`` are plain
    attributes (schedules assign them between calls). ``loss_function`` is ``"huber"`` (smooth L1) or ``"mse"``.
    ``residual_weight`` scales ``loss_residual`` (0 leaves the network where it is, e.g. until the table has
    learnt the maze). The state and observation keys default to the ones ``module`` reads (``set_keys`` renames).
    ``coupling``: ``"joint"`` (both terms fit the hybrid TD error, above), ``"decoupled"`` (the table is plain
    tabular Q-learning, the residual fits what it leaves over) or ``"advantage"`` (that table, the residual fits
    the sampled advantage; module docstring); only ``"joint"`` reads a target copy, the others make none
    (``loss.delay_residual`` is then False).
    ``next_action`` (``"decoupled"`` and ``"advantage"``): the table bootstraps from ``max_a' T[s', a']``
    (``"table"``: plain tabular Q-learning) or from ``T[s', a*]`` with ``a* = argmax_a' (T[s', a'] +
    f_theta(o')[a'])``, the action the hybrid agent takes (``"hybrid"``; module docstring).
    ``action_gap`` (in ``[0, 1)``): advantage learning (module docstring); 0: off.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys (``loss.set_keys(...)``); ``reward``, ``done``, ``terminated`` are read under
        ``"next"``."""

        state: NestedKey = "state"
        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    # what LossModule.convert_to_functional registers (the residual, its parameters and their target copy)
    residual: nn.Module
    residual_params: TensorDictParams
    target_residual_params: TensorDictParams

    def __init__(self, module: HybridQ, gamma: float = 0.99, alpha: float = 0.1, delay_residual: bool = True,
                 loss_function: str = "huber", duplicates: str = "sequential", coupling: str = "joint",
                 next_action: str = "table", action_gap: float = 0.0):
        super().__init__()
        if not 0.0 <= action_gap < 1.0:
            raise ValueError(f"action_gap must be in [0, 1), got {action_gap}")
        self.action_gap = action_gap
        if coupling not in _COUPLINGS:
            raise ValueError(f"coupling must be one of {_COUPLINGS}, got {coupling!r}")
        if next_action not in _NEXT_ACTIONS:
            raise ValueError(f"next_action must be one of {_NEXT_ACTIONS}, got {next_action!r}")
        if next_action == "hybrid" and coupling == "joint":
            raise ValueError("next_action='hybrid' needs coupling 'decoupled' or 'advantage'; with coupling='joint' "
                             "set next_action='table' (joint bootstraps from max of the hybrid Q already)")
        self.coupling = coupling
        self.next_action = next_action
        if duplicates not in DUPLICATES:
            raise ValueError(f"duplicates must be one of {DUPLICATES}, got {duplicates!r}")
        if loss_function not in ("huber", "mse"):
            raise ValueError(f"loss_function must be 'huber' or 'mse', got {loss_function!r}")
        self.module = module
        self.set_keys(state=module.in_keys[0], observation=module.in_keys[1])  # what the module reads, by default
        self.gamma = gamma
        self.alpha = alpha
        self.loss_function = loss_function
        self.duplicates = duplicates
        self.residual_weight = 1.0
        self.delay_residual = bool(delay_residual) and coupling == "joint"  # only joint bootstraps through it
        if self.delay_residual:
            self.convert_to_functional(module.residual, "residual", create_target_params=True)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No value estimator: the keys are read directly."""

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.state, k.observation, k.action, ("next", k.state), ("next", k.observation), ("next", k.reward),
                ("next", k.terminated)]

    @property
    def out_keys(self) -> list[NestedKey]:
        return ["loss_residual", "loss_td", "td_error_abs_mean", "residual_abs_mean"]

    def _bootstrap_residual(self, td: TensorDictBase) -> torch.Tensor:
        """The residual term of the bootstrap: the target copy's (``delay_residual``) or the online residual's."""
        if not self.delay_residual:
            return self.module.residual_values(td)
        with self.target_residual_params.to_module(self.module.residual):
            return self.module.residual_values(td)

    @staticmethod
    def _squeeze(td: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = td.get(key)
        if value.ndim == td.batch_dims + 1 and value.shape[-1] == 1:
            value = value.squeeze(-1)
        return value

    def _view(self, td: TensorDictBase) -> TensorDictBase:
        """The entries the module reads, with the keys it expects (``set_keys`` may rename them here)."""
        k = self.tensor_keys
        state_key, obs_key = self.module.in_keys
        return TensorDict({state_key: td.get(k.state), obs_key: td.get(k.observation)}, batch_size=td.batch_size)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        td = tensordict.reshape(-1)
        table = self.module.table
        now, nxt = self._view(td), self._view(td.get("next"))
        action = self._squeeze(td, k.action)
        if action.ndim == 2:  # one-hot actions
            action = action.argmax(-1)
        if action.is_floating_point():
            raise TypeError(f"HybridQLoss needs integer (or one-hot) actions, got dtype {action.dtype}")
        action = action.long()
        next_td = td.get("next")
        stop_key = k.terminated if k.terminated in next_td.keys(True) else k.done
        reward = self._squeeze(next_td, k.reward).to(table.dtype)
        terminated = self._squeeze(next_td, stop_key).to(table.dtype)
        state = self.module.qtable._index(now)

        plain_table = self.coupling != "joint"  # decoupled and advantage: the table is plain tabular Q-learning
        residual_now = self.module.residual_values(now)  # with grad: the loss's term; detached: the action gap's
        with torch.no_grad():
            next_q = self.module.table_values(nxt)
            if not plain_table:
                next_q = next_q + self._bootstrap_residual(nxt)
            if self.next_action == "hybrid":  # the table evaluates the action the agent would take (never joint)
                chosen = (next_q + self.module.residual_values(nxt)).argmax(-1, keepdim=True)
                next_value = next_q.gather(-1, chosen).squeeze(-1)
            else:
                next_value = next_q.max(-1).values
            target = reward + self.gamma * (1.0 - terminated) * next_value
            table_sa = table[state, action]  # a copy: the table update below does not change it
            if self.action_gap:  # lowered by beta times the gap of the value the target is for (the hybrid's, joint)
                values = table[state] if plain_table else table[state] + residual_now.detach()
                target = target - self.action_gap * (values.max(-1).values - values.gather(
                    -1, action.unsqueeze(-1)).squeeze(-1))
            # what the residual's output is compared with: T[s, a] (so it fits y - T[s, a]) or, for advantage,
            # max_b T[s, b] (so it fits the sampled advantage y - V_T(s))
            baseline = table[state].max(-1).values if self.coupling == "advantage" else table_sa

        residual_sa = residual_now.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        error = target - (baseline + residual_sa)  # gradient reaches theta only
        delta = (target - (table_sa + residual_sa)).detach()  # the hybrid Q's TD error (logged)
        table_step(table, state, action, target - table_sa if plain_table else delta, self.alpha, self.duplicates)

        if self.loss_function == "huber":
            loss = nn.functional.smooth_l1_loss(baseline + residual_sa, target)
        else:
            loss = error.pow(2).mean()
        return TensorDict(
            {"loss_residual": loss * self.residual_weight, "loss_td": delta.pow(2).mean(),
             "td_error_abs_mean": delta.abs().mean(), "residual_abs_mean": residual_sa.detach().abs().mean()},
            batch_size=[],
        )

