"""An LSTMModule whose recurrent mode runs one time loop over the batch's rows, restarting at episode starts in
place, instead of cutting the rows into padded per-episode windows.

Why: PPO's update runs the LSTM over ``[rows, T]`` minibatches in which most rows hold an episode start
somewhere inside them. TorchRL's ``pad`` backend then splits every such row into per-episode windows padded to
``T`` (about twice the rows), runs ``nn.LSTM`` on the packed result and scatters it back; on CPU, ``nn.LSTM``'s
backward also builds a full-size zero gradient for every time step's slice of its input gates. TorchRL's
reset-aware ``scan`` backend would avoid both but needs ``hoptorch`` and ``torch.compile``. This module does what
that backend does, eagerly: the input gates for every step in one matrix product, then ``T`` steps of
``h @ W_hh``, where a step whose ``is_init`` is set starts from the state stored at that step (the primer's zeros
at an episode start), exactly as the split windows start from their first step's stored state. Same weights and
parameter names as :class:`~torchrl.modules.LSTMModule` (checkpoints load either way); one step at a time
(collection, evaluation) it is TorchRL's code unchanged. ``tests/test_sequence_lstm.py`` checks outputs and
gradients against TorchRL's recurrent mode; ``benchmarks/recurrent_update.py`` times the two.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.autograd.function import once_differentiable
from torchrl.modules import LSTMModule

__all__ = ["SequenceLSTMModule"]


class SequenceLSTMModule(LSTMModule):
    """:class:`~torchrl.modules.LSTMModule` (same arguments) with a reset-aware time loop in recurrent mode.

    Handles a one-layer, unidirectional ``nn.LSTM`` with biases and no projection (what TorchRL builds from
    ``input_size`` / ``hidden_size``); anything else, and every call outside recurrent mode, goes to TorchRL's
    forward. In recurrent mode the state keys it writes at each step hold the state after that step (TorchRL's
    pad path writes zeros there but at each window's end); the loss and GAE read only the output key.
    """

    def _loops(self) -> bool:
        lstm = self.lstm
        return (isinstance(lstm, nn.LSTM) and lstm.num_layers == 1 and not lstm.bidirectional
                and lstm.proj_size == 0 and lstm.bias and lstm.batch_first)

    def forward(self, tensordict):
        if not self.recurrent_mode or not self._loops():
            return super().forward(tensordict)
        if tensordict.ndim == 0:
            raise ValueError("SequenceLSTMModule in recurrent mode needs a tensordict with a time dimension")
        shape = tensordict.shape
        rows = tensordict.reshape(-1, shape[-1]) if tensordict.ndim != 2 else tensordict
        x = rows.get(self.in_keys[0])
        h_stored, c_stored = rows.get(self.in_keys[1], None), rows.get(self.in_keys[2], None)
        is_init = rows.get("is_init").reshape(rows.shape)
        y, h, c = self._run(x, h_stored, c_stored, is_init)
        rows.set(self.out_keys[0], y)
        rows.set(self.out_keys[1], h)
        rows.set(self.out_keys[2], c)
        if rows is not tensordict:
            tensordict.update(rows.reshape(shape))
        return tensordict

    def _run(self, x: torch.Tensor, h_stored: torch.Tensor | None, c_stored: torch.Tensor | None,
             is_init: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``x`` [B, T, I], stored states [B, T, 1, H] (None: zeros), ``is_init`` [B, T] -> the output [B, T, H]
        and the states after each step [B, T, 1, H]."""
        lstm = self.lstm
        batch, steps = x.shape[:2]
        if h_stored is None:
            h_stored = c_stored = x.new_zeros(batch, steps, 1, lstm.hidden_size)
        gates_x = torch.nn.functional.linear(x.transpose(0, 1), lstm.weight_ih_l0, lstm.bias_ih_l0 + lstm.bias_hh_l0)
        h_stored, c_stored = h_stored[:, :, 0].transpose(0, 1), c_stored[:, :, 0].transpose(0, 1)
        starts = is_init.transpose(0, 1).unsqueeze(-1)
        restarts = frozenset(t for t, any_row in enumerate(is_init.any(0).tolist()) if t and any_row)
        args = (gates_x, lstm.weight_hh_l0, h_stored, c_stored, starts, restarts)
        if torch.is_grad_enabled() and (gates_x.requires_grad or lstm.weight_hh_l0.requires_grad):
            hs, cs = _LSTMSequence.apply(*args)
        else:  # GAE's values: nothing to keep for a backward
            hs, cs, _ = _loop(*args, keep=False)
        hs, cs = hs.transpose(0, 1), cs.transpose(0, 1)
        return hs, hs.unsqueeze(-2), cs.unsqueeze(-2)


class _LSTMSequence(torch.autograd.Function):
    """The LSTM's time loop with a hand-written backward: ``T`` small steps each way instead of autograd's
    dozen nodes a step, and the recurrent weights' gradient as one product over all steps.

    Time-major: ``gates_x`` [T, B, 4H] (input gates, both biases added), ``h_stored`` / ``c_stored`` [T, B, H]
    (row ``b`` starts from step 0's, and from step ``t``'s wherever ``starts[t, b]``), ``starts`` [T, B, 1]
    bool, ``restarts`` the steps ``t > 0`` where some row starts. Returns the states after each step,
    [T, B, H] twice. The stored states are data (what the collector recorded): no gradient goes to them, nor
    from a restarted step into the step before it. Gate order i, f, g, o, as ``nn.LSTM``.
    """

    @staticmethod
    def forward(ctx, gates_x, w_hh, h_stored, c_stored, starts, restarts):
        hs, cs, saved = _loop(gates_x, w_hh, h_stored, c_stored, starts, restarts, keep=True)
        ctx.save_for_backward(w_hh, *saved, starts)
        ctx.restarts = restarts
        ctx.set_materialize_grads(False)
        return hs, cs

    @staticmethod
    @once_differentiable
    def backward(ctx, d_hs, d_cs):
        w_hh, h_prev, c_prev, sig, g, tc, starts = ctx.saved_tensors
        steps, batch, size = h_prev.shape
        i, f, o = sig[..., :size], sig[..., size:2 * size], sig[..., 3 * size:]
        # what each gate's pre-activation gradient is, per unit of the cell's (i, f, g) or the output's (o)
        by_cell = torch.stack((g * i * (1 - i), c_prev * f * (1 - f), i * (1 - g * g)), 2)  # [T, B, 3, H]
        by_output = tc * o * (1 - o)
        cell_by_output = o * (1 - tc * tc)
        d_gates = torch.empty(steps, batch, 4 * size, dtype=h_prev.dtype, device=h_prev.device)
        d_gates_cell = d_gates[..., :3 * size].view(steps, batch, 3, size)
        carry_h = carry_c = None
        for t in range(steps - 1, -1, -1):
            dh = d_hs[t] if d_hs is not None else torch.zeros_like(h_prev[t])
            if carry_h is not None:
                dh = dh + carry_h
            dc = dh * cell_by_output[t]
            if d_cs is not None:
                dc += d_cs[t]
            if carry_c is not None:
                dc += carry_c
            torch.mul(by_cell[t], dc.unsqueeze(1), out=d_gates_cell[t])
            torch.mul(dh, by_output[t], out=d_gates[t, :, 3 * size:])
            if t == 0:
                break
            carry_h = d_gates[t] @ w_hh
            carry_c = dc * f[t]
            if t in ctx.restarts:  # these rows' step t did not read step t - 1's state
                carry_h.masked_fill_(starts[t], 0.0)
                carry_c.masked_fill_(starts[t], 0.0)
        d_w_hh = d_gates.reshape(-1, 4 * size).t() @ h_prev.reshape(-1, size)
        return d_gates, d_w_hh, None, None, None, None


def _loop(gates_x, w_hh, h_stored, c_stored, starts, restarts, keep: bool):
    """The forward time loop of :class:`_LSTMSequence` (same arguments): the states after each step, and with
    ``keep`` what the backward needs (the state each step read, its gates' sigmoids, ``tanh`` of its cell input
    and of its new cell state)."""
    size = w_hh.shape[1]
    w_t = w_hh.t()
    h, c = h_stored[0], c_stored[0]
    h_prev, c_prev, sigmoids, cells, tanh_c, hs, cs = [], [], [], [], [], [], []
    for t in range(gates_x.shape[0]):
        if t in restarts:
            h = torch.where(starts[t], h_stored[t], h)
            c = torch.where(starts[t], c_stored[t], c)
        gates = torch.addmm(gates_x[t], h, w_t)
        sig = gates.sigmoid()
        g = gates[:, 2 * size:3 * size].tanh()
        if keep:
            h_prev.append(h)
            c_prev.append(c)
        c = torch.addcmul(sig[:, size:2 * size] * c, sig[:, :size], g)
        tc = c.tanh()
        h = sig[:, 3 * size:] * tc
        if keep:
            sigmoids.append(sig)
            cells.append(g)
            tanh_c.append(tc)
        hs.append(h)
        cs.append(c)
    saved = tuple(map(torch.stack, (h_prev, c_prev, sigmoids, cells, tanh_c))) if keep else ()
    return torch.stack(hs), torch.stack(cs), saved
