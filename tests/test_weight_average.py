"""average_from: the final policy is the mean of the weights after every update from a frame on."""

from types import SimpleNamespace

import pytest
import torch

from guidedog.config import ConfigError
from guidedog.training import Hook, train
from guidedog.training.checkpoint import load_checkpoint
from guidedog.training.hooks import WeightAverageHook


def net_with_buffer():
    net = torch.nn.Linear(2, 1)
    net.register_buffer("steps", torch.tensor(7))
    return net


def play(hook, net, updates, trainer):
    for k, frames in updates:
        with torch.no_grad():
            net.weight.fill_(k)
            net.bias.fill_(-k)
        trainer.frames, trainer.done = frames, frames == 40
        hook.on_update(trainer)


def test_the_mean_of_the_updates_from_the_frame_on_is_loaded_at_the_end():
    net, trainer = net_with_buffer(), SimpleNamespace(frames=0, done=False, metrics={})
    hook = WeightAverageHook({"net": net}, start=20)
    play(hook, net, [(0, 10), (1, 20), (2, 30), (3, 40)], trainer)
    assert torch.equal(net.weight, torch.full((1, 2), 2.0)) and float(net.bias.detach()) == -2.0  # updates 1-3
    assert int(net.steps) == 7 and trainer.metrics["train/averaged_updates"] == 3
    hook.on_end(trainer)  # loaded once: the end does not load it again
    assert torch.equal(net.weight, torch.full((1, 2), 2.0))

    # a resumed run averages on from the saved mean
    net = net_with_buffer()
    first = WeightAverageHook({"net": net}, start=20)
    play(first, net, [(0, 10), (1, 20)], trainer)
    resumed = WeightAverageHook({"net": net}, start=20)
    resumed.load_state_dict(first.state_dict())
    play(resumed, net, [(2, 30), (3, 40)], trainer)
    assert torch.equal(net.weight, torch.full((1, 2), 2.0))


def test_a_run_that_ends_before_the_frame_keeps_its_weights():
    net, trainer = net_with_buffer(), SimpleNamespace(frames=0, done=False, metrics={})
    hook = WeightAverageHook({"net": net}, start=50)
    play(hook, net, [(0, 10), (5, 40)], trainer)
    hook.on_end(trainer)
    assert torch.equal(net.weight, torch.full((1, 2), 5.0))
    with pytest.raises(ValueError, match=">= 1"):
        WeightAverageHook({"net": net}, start=0)


TINY = dict(layout="simple", num_envs=2, frames_per_batch=32, minibatch_size=32, epochs=1, total_frames=128,
            eval_episodes=1, eval_every=0, media=False, progress=False, time_limit=8, seed=3)


def test_last_pt_holds_the_mean_of_the_training_weights(tmp_path):
    """The same run twice: without averaging, a hook records the weights after every update; with
    average_from=64, last.pt (and what the final evaluation scored) is their mean over the updates at 64 frames
    and later, while the run itself learnt the same."""
    seen = []

    class Record(Hook):
        def on_update(self, trainer):
            if trainer.frames >= 64:
                seen.append({k: v.clone() for k, v in trainer.modules["actor_critic"].state_dict().items()})

    train("ppo", run_dir=str(tmp_path / "plain"), hooks=[Record()], **TINY)
    train("ppo", run_dir=str(tmp_path / "averaged"), average_from=64, **TINY)
    plain = load_checkpoint(tmp_path / "plain")["modules"]["actor_critic"]
    averaged = load_checkpoint(tmp_path / "averaged")["modules"]["actor_critic"]
    assert len(seen) == 3  # updates at 64, 96 and 128 frames
    for key, value in averaged.items():
        mean = torch.stack([s[key].double() for s in seen]).mean(0).to(value.dtype)
        torch.testing.assert_close(value, mean, msg=key)
    assert any(not torch.equal(plain[k], averaged[k]) for k in plain)


def test_average_from_past_the_budget_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="'average_from' \\(500\\) is past total_frames \\(128\\)"):
        train("ppo", run_dir=str(tmp_path / "r"), average_from=500, **TINY)
