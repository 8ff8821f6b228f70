"""The recurrent (LSTM) PPO policy (issue 15's map_free agent): its state in the batched collector, the sequence
update, a tiny run end to end with resume and evaluation, and its config errors."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.modules import recurrent_mode, set_recurrent_mode
from torchrl.objectives import ClipPPOLoss

from guidedog.algorithms import get_algorithm
from guidedog.collectors import make_collector
from guidedog.config import ConfigError
from guidedog.envs import make_env, resolve_layout
from guidedog.modules import lstm_of, recurrent_transforms
from guidedog.training import Hook, train
from guidedog.training.checkpoint import load_checkpoint
from guidedog.training.evaluation import evaluate_run
from guidedog.training.updaters import RecurrentOnPolicyUpdater, make_updater

PPO = get_algorithm("ppo")
SMALL = dict(observation_mode="map_free", recurrent="lstm", recurrent_hidden=16, shared=(32,), actor_hidden=(16,),
             critic_hidden=(16,))
H, C = ("recurrent_state_h", "recurrent_state_c")


def recurrent_ppo(num_envs=4, time_limit=5, **overrides):
    """The recurrent PPO's parts on a batched `simple` env built with ppo's transforms, as training builds it."""
    torch.manual_seed(0)
    cfg = PPO.default_config(**SMALL, **overrides)
    env = TransformedEnv(make_env("simple", num_envs=num_envs, seed=0, time_limit=time_limit),
                         Compose(*PPO.transforms(cfg, resolve_layout("simple"))))
    return cfg, env, PPO.build(cfg, env)


def collect(env, policy, frames, batches=1):
    """``batches`` batches from the library's collector; sub-env i starts i macro-steps into its episode, so the
    episodes of the batch end at different steps (partial resets inside the batched env)."""
    collector = make_collector(env, policy, frames_per_batch=frames, total_frames=frames * batches)
    env.base_env.sim.steps[:] = torch.arange(env.batch_size[0]).numpy()
    out = [b.clone() for b in collector]
    collector.shutdown(close_env=False)
    return out


def test_the_state_resets_at_episode_starts_and_is_carried_within_episodes_in_the_batched_collector():
    _, env, parts = recurrent_ppo(time_limit=5)
    first, second = collect(env, parts.policy, frames=4 * 9, batches=2)
    batch = torch.cat([first, second], dim=1)  # [4 sub-envs, 18 steps]
    is_init = batch["is_init"].squeeze(-1)
    done = batch["next", "done"].squeeze(-1)
    ends = [set(torch.nonzero(done[i]).flatten().tolist()) for i in range(4)]
    assert len({min(e) for e in ends}) == 4  # the sub-envs' episodes end at different steps
    assert torch.equal(is_init[:, 1:], done[:, :-1])  # an episode starts right after one ends, and only then
    assert is_init[:, 0].all()
    h, c = batch[H], batch[C]
    assert h.shape == (4, 18, 1, 16)
    start = is_init[..., None, None].expand_as(h)
    assert (h[start] == 0).all() and (c[start] == 0).all()  # zero on every episode's first step
    carried = ~is_init[:, 1:]
    assert (h[:, 1:][carried].abs().sum(-1) > 0).all()  # non-zero inside an episode
    # ... and what the policy output on the step before, also across the two batches' seam
    assert torch.equal(h[:, 1:][carried], batch["next", H][:, :-1][carried])
    assert torch.equal(c[:, 1:][carried], batch["next", C][:, :-1][carried])
    env.close()


def test_recurrent_mode_over_sequences_equals_the_step_by_step_unroll_across_episode_boundaries():
    cfg, env, parts = recurrent_ppo(time_limit=5)
    _, batch = collect(env, parts.policy, frames=4 * 12, batches=2)
    assert not batch["is_init"][:, 0].all()  # rows start inside episodes, from the state carried from batch 1 ...
    assert batch["is_init"][:, 1:].any()  # ... and episodes restart inside the rows
    model = parts.modules["actor_critic"]
    actor, critic = model.get_policy_operator(), model.get_value_operator()
    with torch.no_grad():
        with set_recurrent_mode(True):
            logits = actor(batch.clone())["logits"]
            parts.advantage(batch)  # state_value and ("next", "state_value") over the [4, 12] sequences
        torch.testing.assert_close(logits, batch["logits"])  # what the collector computed one step at a time
        # the critic unrolled step by step: each step from the state the collector carried into it ...
        values = torch.stack([critic(batch[:, t].exclude("state_value"))["state_value"] for t in range(12)], 1)
        torch.testing.assert_close(batch["state_value"], values)
        # ... and the next observation's value from the state after the step (the episode goes on into it)
        nxt = batch["next"]
        ahead = TensorDict({"observation": nxt["observation"], H: nxt[H], C: nxt[C],
                            "is_init": torch.zeros_like(nxt["is_init"])}, batch_size=batch.batch_size)
        torch.testing.assert_close(batch["next", "state_value"], critic(ahead)["state_value"])
        # the loss over the [4, 12] sequences equals the loss of the 48 frames each from the state the collector
        # carried into it, [48, 1] (TorchRL's losses always run in recurrent mode; the trunk runs first, as in the
        # update)
        sequences = parts.loss(parts.trunk(batch.clone()))
        frames = parts.loss(parts.trunk(batch.reshape(-1, 1).clone()))
    for key in ("loss_objective", "loss_critic", "loss_entropy"):
        torch.testing.assert_close(sequences[key], frames[key])
    assert abs(float(sequences["kl_approx"])) < 1e-6  # the ratio is 1 before any update
    env.close()


def test_the_update_shuffles_whole_sub_env_sequences():
    cfg, env, parts = recurrent_ppo(num_envs=4, time_limit=5, minibatch_size=16, epochs=2)
    (batch,) = collect(env, parts.policy, frames=4 * 8)
    updater = make_updater("on_policy", parts)
    assert isinstance(updater, RecurrentOnPolicyUpdater)
    seen, loss = [], parts.loss

    def spy(minibatch):
        assert recurrent_mode()  # the LSTM runs over the sequence, gradients flowing back through time
        seen.append(minibatch)
        return loss(minibatch)

    parts.loss = spy
    before = [p.detach().clone() for p in loss.parameters()]
    metrics = updater.update(batch, 32)
    assert [tuple(m.shape) for m in seen] == [(2, 8)] * 4  # 16 frames // 8 steps = 2 rows, 2 minibatches, 2 epochs
    for epoch in (seen[:2], seen[2:]):  # each epoch: every sub-env's row once, whole and in time order
        rows = torch.cat([m["observation"] for m in epoch])
        which = [[i for i in range(4) if torch.equal(row, batch["observation"][i])] for row in rows]
        assert sorted(w for (w,) in which) == [0, 1, 2, 3]
    assert metrics["train/skipped_updates"] == 0 and "train/loss_objective" in metrics
    assert any(not torch.equal(a, b) for a, b in zip(before, loss.parameters(), strict=True))
    env.close()


def test_the_lstm_trunk_run_once_takes_the_two_pass_losss_gradients():
    """The recurrent PPO's update runs the trunk (MLP and LSTM) once per minibatch of rows: in recurrent mode
    the gradients are those of ClipPPOLoss on the whole actor and critic, which unrolls the LSTM twice."""
    cfg, env, parts = recurrent_ppo(num_envs=4, time_limit=5)
    (batch,) = collect(env, parts.policy, frames=4 * 8)
    model = parts.modules["actor_critic"]
    params = list(model.parameters())
    two_pass = ClipPPOLoss(model.get_policy_operator(), model.get_value_operator(), entropy_coeff=cfg.entropy_coef,
                           critic_coeff=cfg.critic_coef, normalize_advantage=cfg.normalize_advantage)
    grads = []
    with set_recurrent_mode(True):
        with torch.no_grad():
            parts.advantage(batch)
        for loss, trunk in ((two_pass, None), (parts.loss, parts.trunk)):
            for p in params:
                p.grad = None
            rows = batch.reshape(-1, batch.shape[-1]).clone()
            out = loss(trunk(rows) if trunk is not None else rows)
            (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
            grads.append([p.grad.clone() for p in params])
    assert any(p is q for p in params for q in lstm_of(model).parameters())
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
    env.close()


def test_the_primer_matches_the_lstms_own():
    _, env, parts = recurrent_ppo()
    own = lstm_of(parts.modules["actor_critic"]).make_tensordict_primer()
    ours = recurrent_transforms(16)[1]
    assert own.primers == ours.primers
    env.close()


class StopAt(Hook):
    name = "stop_at_frames"

    def on_update(self, trainer):
        if trainer.frames >= 128:
            trainer.stop("128 frames")


def test_a_tiny_recurrent_run_trains_checkpoints_resumes_and_evaluates(tmp_path):
    args = dict(layout="simple", observation_mode="map_free", recurrent="lstm", num_envs=2, frames_per_batch=64,
                minibatch_size=32, eval_episodes=1, time_limit=20, media=False, progress=False, total_frames=256)
    train("ppo", run_dir=str(tmp_path / "whole"), **args)
    assert (tmp_path / "whole" / "checkpoints" / "last.pt").is_file()
    # stopped halfway and resumed, the run ends with the unbroken run's weights, bit for bit: the recurrent state
    # the collector carried is in the checkpoint's world
    train("ppo", run_dir=str(tmp_path / "split"), hooks=[StopAt()], **args)
    assert load_checkpoint(tmp_path / "split")["counters"]["frames"] == 128
    train("ppo", resume=str(tmp_path / "split"), progress=False)
    whole, split = load_checkpoint(tmp_path / "whole"), load_checkpoint(tmp_path / "split")
    assert split["counters"]["frames"] == 256
    for key, value in whole["modules"]["actor_critic"].items():
        assert torch.equal(value, split["modules"]["actor_critic"][key]), key
    train("ppo", resume=str(tmp_path / "whole"), total_frames=320, progress=False)  # a longer budget on resume
    assert load_checkpoint(tmp_path / "whole")["counters"]["frames"] == 320
    result = evaluate_run(tmp_path / "whole", episodes=2)
    assert result["episodes"] == 2 and result["frames"] == 320


def test_recurrent_config_errors():
    with pytest.raises(ConfigError, match="'recurrent'"):
        PPO.default_config(recurrent="gru")
    with pytest.raises(ConfigError, match="'recurrent'.*collector=ray"):
        PPO.default_config(recurrent="lstm", collector="ray")
    with pytest.raises(ConfigError, match="recurrent"):
        train("dqn", recurrent="lstm", progress=False)
    cfg = PPO.default_config(**SMALL)
    env = make_env("simple", num_envs=1, seed=0)  # without ppo's transforms: no is_init, no state keys
    with pytest.raises(ValueError, match="lacks recurrent_state_h"):
        PPO.build(cfg, TransformedEnv(env, Compose(*PPO.transforms(PPO.default_config(
            observation_mode="map_free"), resolve_layout("simple")))))
