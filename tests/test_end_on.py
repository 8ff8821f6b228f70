"""end_on: training episodes that end at an event (a collision, the handler's collision), evaluations whole."""

import csv

import pytest
import torch

from guidedog.algorithms.ppo import PPOConfig
from guidedog.config import ConfigError, apply_overrides
from guidedog.envs import make_env
from guidedog.training.envs import world_options


def _play(env, actions, module=None):
    """Step ``env`` with the given (T, N) macro indices, sub-envs reset as they end (TorchRL's auto-reset): the
    per-step events and done flags. ``module`` (e.g. an :class:`EndOnSwitch`) writes its keys before each step."""
    td, out = env.reset(), []
    for a in actions:
        td["action"] = a
        td, after = env.step_and_maybe_reset(td if module is None else module(td))
        out.append(td["next"].select("collision", "terminated", "truncated", "done").clone())
        td = after
    return torch.stack(out)


def _collisions(run_dir, after=None, upto=None) -> list[int]:
    """The collisions of each training episode in ``run_dir``'s episodes.csv recorded at more than ``after`` and
    at most ``upto`` frames."""
    with open(run_dir / "episodes.csv") as f:
        return [int(r["collisions"]) for r in csv.DictReader(f)
                if (after is None or int(r["frames"]) > after) and (upto is None or int(r["frames"]) <= upto)]


def test_an_episode_ends_at_its_first_collision_only_with_end_on():
    actions = torch.randint(0, 4, (120, 8), generator=torch.Generator().manual_seed(0))
    plain = _play(make_env("simple", num_envs=8, seed=0, body="fast"), actions)
    ended = _play(make_env("simple", num_envs=8, seed=0, body="fast", end_on=("collision",)), actions)
    first = plain["collision"].squeeze(-1).float().argmax(0)  # each sub-env's first collision macro
    hit = plain["collision"].squeeze(-1).any(0)
    assert hit.sum() >= 2  # random macros walk into walls
    for i in hit.nonzero().flatten():
        t = int(first[i])
        assert not plain["terminated"][t, i] and ended["terminated"][t, i] and ended["done"][t, i]
        assert not ended["done"][:t, i].any()  # the same episode up to there: nothing else ended it
    assert (ended["terminated"] | ~ended["collision"]).all()  # later episodes too: every collision ends one


def test_a_bad_event_is_a_one_line_error():
    with pytest.raises(ValueError, match="end_on: 'colision' is not a bool event"):
        make_env("simple", num_envs=1, body="fast", end_on=("colision",))
    with pytest.raises(ConfigError, match="did you mean collision"):
        apply_overrides(PPOConfig(), ["end_on=[colision]"])
    with pytest.raises(ConfigError, match="handler_collision needs handler=on"):
        apply_overrides(PPOConfig(), ["end_on=[handler_collision]"])


def test_only_training_worlds_end_early():
    cfg = apply_overrides(PPOConfig(layout="dynamic"), ["handler=on", "end_on=[collision,handler_collision]"])
    assert world_options(cfg, curriculum=False, training=True)["end_on"] == ("collision", "handler_collision")
    assert "end_on" not in world_options(cfg, curriculum=False, training=False)
    assert "end_on" not in world_options(PPOConfig(end_on=()), curriculum=False, training=True)  # off: the old options


def test_the_switch_turns_end_on_off_and_on_per_step():
    """With "end_on_active" False the world plays on past a collision as without end_on; True ends there."""
    from guidedog.training.hooks import EndOnSwitch

    actions = torch.randint(0, 4, (120, 8), generator=torch.Generator().manual_seed(0))
    plain = _play(make_env("simple", num_envs=8, seed=0, body="fast"), actions)
    switch = EndOnSwitch(False)
    env = make_env("simple", num_envs=8, seed=0, body="fast", end_on=("collision",))
    off = _play(env, actions, switch)
    assert plain["collision"].any() and torch.equal(off["terminated"], plain["terminated"])
    switch.set(True)
    ends = _play(env, actions, switch)
    assert ends["collision"].any() and (ends["terminated"] | ~ends["collision"]).all()


def test_end_on_from_switches_on_at_its_frame_count(tmp_path):
    """A run with end_on=[collision] from 512 frames on: before, training episodes play on past collisions (some
    record several); after, every episode with a collision ended at it (exactly one)."""
    from guidedog.training import train

    train("ppo", layout="simple", body="fast", eval_body="same", num_envs=8, total_frames=1536, frames_per_batch=256,
          minibatch_size=128, epochs=1, time_limit=60, eval_episodes=1, eval_every=0, progress=False, media=False,
          end_on=("collision",), end_on_from=512, run_dir=str(tmp_path))
    before = _collisions(tmp_path, upto=512)
    after = _collisions(tmp_path, after=512 + 60 * 8)  # started after the switch
    assert max(before) > 1 and after and max(after) == 1


def test_end_on_from_needs_end_on():
    with pytest.raises(ConfigError, match="'end_on_from' needs end_on"):
        apply_overrides(PPOConfig(), ["end_on=[]", "end_on_from=1000"])
    with pytest.raises(ConfigError, match="end_on_from"):
        apply_overrides(PPOConfig(), ["end_on_from=-1"])


def test_end_on_from_reaches_collector_worker_processes(tmp_path):
    """The same switch under a MultiSyncCollector with 2 workers: their env copies end episodes at a collision only
    after it, so the switch reached them with the policy's weights."""
    from guidedog.training import train

    train("q", layout="simple", body="fast", eval_body="same", num_envs=2, num_workers=2, total_frames=1024,
          time_limit=40, eval_episodes=1, eval_every=0, progress=False, media=False, end_on=("collision",),
          end_on_from=384, run_dir=str(tmp_path))
    before = _collisions(tmp_path, upto=384)
    after = _collisions(tmp_path, after=384 + 40 * 2 * 2)
    assert max(before) > 1 and after and max(after) == 1


def test_a_run_resumed_past_end_on_from_ends_episodes_from_its_first_batch(tmp_path):
    """The switch is not in the checkpoint: the hook sets it from the restored frame count on start. A run stopped
    at 768 frames with end_on_from=512 and resumed to 1536 logs the switch on at every batch after the resume, and
    its episodes (all started after it: the envs are new) record at most one collision."""
    from guidedog.training import train

    kwargs = dict(layout="simple", body="fast", eval_body="same", num_envs=8, frames_per_batch=256,
                  minibatch_size=128, epochs=1, time_limit=60, eval_episodes=1, eval_every=0, progress=False,
                  media=False)
    train("ppo", total_frames=768, end_on=("collision",), end_on_from=512, run_dir=str(tmp_path), **kwargs)
    train("ppo", resume=str(tmp_path), total_frames=1536, progress=False)
    with open(tmp_path / "metrics" / "scalars" / "train" / "end_on_active.csv") as f:
        active = {int(frames): float(value) for frames, value in csv.reader(f)}
    assert [active[f] for f in (256, 512, 768, 1024, 1280, 1536)] == [0.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    after = _collisions(tmp_path, after=768)
    assert after and max(after) <= 1
