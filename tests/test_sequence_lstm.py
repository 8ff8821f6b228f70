"""SequenceLSTMModule computes what TorchRL's LSTMModule computes, outputs and gradients, in and out of recurrent
mode, on rows with episode starts anywhere in them."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import LSTMModule, set_recurrent_mode

from guidedog.modules.sequence_lstm import SequenceLSTMModule

KEYS = dict(in_keys=["embedding", "h", "c"], out_keys=["hidden", ("next", "h"), ("next", "c")])


def pair(input_size=6, hidden_size=5, **lstm):
    torch.manual_seed(0)
    ref = LSTMModule(input_size=input_size, hidden_size=hidden_size, **lstm, **KEYS)
    ours = SequenceLSTMModule(input_size=input_size, hidden_size=hidden_size, **lstm, **KEYS)
    ours.load_state_dict(ref.state_dict())  # same parameter names: a checkpoint of either loads into the other
    return ref, ours


def rows(batch=7, steps=9, input_size=6, hidden_size=5, layers=1, starts=((0, 0), (1, 4), (1, 7), (2, 8), (4, 1))):
    """Random inputs and stored states; ``starts`` (row, step) are episode starts (is_init), where the stored
    state is random too, not zeros, so a module that restarted from zeros instead of it would differ."""
    torch.manual_seed(1)
    is_init = torch.zeros(batch, steps, 1, dtype=torch.bool)
    for b, t in starts:
        is_init[b, t] = True
    return TensorDict({"embedding": torch.randn(batch, steps, input_size),
                       "h": torch.randn(batch, steps, layers, hidden_size),
                       "c": torch.randn(batch, steps, layers, hidden_size), "is_init": is_init}, [batch, steps])


def run(module, td):
    td = td.clone()
    x = td["embedding"].requires_grad_(True)  # the leaf: a module may write a padded copy back into td
    out = module(td)["hidden"]
    (out * torch.linspace(-1, 1, out.numel()).reshape(out.shape)).sum().backward()
    return out.detach(), x.grad, [p.grad.clone() for p in module.parameters()]


@pytest.mark.parametrize("starts", [((0, 0), (1, 4), (1, 7), (2, 8), (4, 1)), (), ((3, 1),)])
def test_recurrent_mode_matches_torchrl_outputs_and_gradients(starts):
    ref, ours = pair()
    td = rows(starts=starts)
    with set_recurrent_mode(True):
        expected, ours_out = run(ref, td), run(ours, td)
    torch.testing.assert_close(ours_out[0], expected[0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ours_out[1], expected[1], rtol=1e-5, atol=1e-6)
    for mine, theirs in zip(ours_out[2], expected[2], strict=True):
        torch.testing.assert_close(mine, theirs, rtol=1e-5, atol=1e-6)


def test_a_restart_reads_the_stored_state_and_cuts_the_gradient_to_the_step_before():
    _, ours = pair()
    td = rows(starts=((1, 4),))
    with set_recurrent_mode(True):
        _, grad, _ = run(ours, td)
        other = td.clone()
        other["h"][1, 4] += 1.0  # only the stored state where row 1 restarts
        changed = ours(other)["hidden"].detach()
        same = ours(td.clone())["hidden"].detach()
    assert torch.equal(changed[1, :4], same[1, :4]) and not torch.allclose(changed[1, 4:], same[1, 4:])
    assert torch.equal(changed[0], same[0])
    # row 1's loss terms after step 4 do not reach its inputs before step 4 (only its own steps 0-3 do)
    td2 = rows(starts=((1, 4),))
    x = td2["embedding"].requires_grad_(True)
    with set_recurrent_mode(True):
        ours(td2)["hidden"][1, 4:].sum().backward()
    assert torch.count_nonzero(x.grad[1, :4]) == 0 and torch.count_nonzero(x.grad[1, 4:]) > 0
    assert grad[1, :4].abs().sum() > 0


def test_states_written_are_each_steps_state_and_no_grad_matches():
    ref, ours = pair()
    td = rows()
    with set_recurrent_mode(True), torch.no_grad():
        out = ours(td.clone())
        expected = ref(td.clone())["hidden"]
    torch.testing.assert_close(out["hidden"], expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["next", "h"][..., 0, :], out["hidden"])  # h after each step is the output


def test_one_step_at_a_time_is_torchrls_and_agrees_with_the_whole_sequence():
    ref, ours = pair()
    td = rows(starts=((0, 0), (2, 3), (5, 6)))
    init = td["is_init"][..., None]
    td["h"], td["c"] = td["h"].masked_fill(init, 0.0), td["c"].masked_fill(init, 0.0)  # the primer's zeros
    with set_recurrent_mode(True), torch.no_grad():
        whole = ours(td.clone())["hidden"]
    h, c, outs = td["h"][:, 0], td["c"][:, 0], []
    with torch.no_grad():
        for t in range(td.shape[1]):
            step = td[:, t].clone()
            if t:  # what the collector carries: the state after the step before
                step["h"], step["c"] = h, c
            mine, theirs = ours(step.clone()), ref(step.clone())
            torch.testing.assert_close(mine["hidden"], theirs["hidden"])
            h, c = mine["next", "h"], mine["next", "c"]
            outs.append(mine["hidden"])
    torch.testing.assert_close(torch.stack(outs, 1), whole, rtol=1e-5, atol=1e-6)


def test_a_two_layer_lstm_falls_back_to_torchrl():
    ref, ours = pair(num_layers=2)
    td = rows(layers=2)
    with set_recurrent_mode(True):
        expected, mine = run(ref, td), run(ours, td)
    torch.testing.assert_close(mine[0], expected[0])
