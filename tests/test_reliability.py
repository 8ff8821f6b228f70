"""Runs that survive: SIGKILL at random moments then resume, and faults inside a run."""

import numpy as np
import pytest
import torch
from scripts import load_benchmark  # tests/scripts.py

from guidedog.algorithms import get_algorithm
from guidedog.logging import read_records
from guidedog.training import Hook, train, train_from_cli
from guidedog.training.checkpoint import load_checkpoint


def test_two_kills_and_resumes_end_as_the_unbroken_run(tmp_path):
    crash = load_benchmark("crash")
    result = crash.crash_test("dqn", kills=2, frames=256, rng=np.random.default_rng(3), root=tmp_path)
    assert result["problems"] == [] and result["kills_survived"] == 2
    assert result["unbroken"] and result["records_equal"] and result["evaluations_equal"] and result["weights_equal"]


class Sabotage(Hook):
    """Breaks things from inside a run: sub-env 1's physics (qvel) once, at ``diverge_at`` frames, or the rewards
    of every batch after ``nan_from`` frames (so every loss is NaN)."""

    def __init__(self, diverge_at=None, nan_from=None, value=1e9):
        self.diverge_at, self.nan_from, self.value = diverge_at, nan_from, value

    def on_batch(self, trainer, batch):
        if self.diverge_at is not None and trainer.frames >= self.diverge_at:
            trainer.env.base_env.sim.batch.bind("qvel")[1] = self.value
            self.diverge_at = None
        if self.nan_from is not None and trainer.frames >= self.nan_from:
            batch["next", "reward"][0] = float("nan")


@pytest.mark.parametrize("value", [1e9, float("nan")])
def test_diverging_physics_in_one_sub_env_ends_its_episode_and_training_goes_on(value, tmp_path):
    summary = train("q", layout="dynamic", total_frames=128, num_envs=4, time_limit=100, eval_episodes=1,
                    progress=False, media=False, run_dir=str(tmp_path), hooks=[Sabotage(diverge_at=40, value=value)])
    records = read_records(tmp_path / "episodes.csv")
    diverged = [r for r in records if r["diverged"]]
    assert summary["frames"] == 128 and len(diverged) == 1  # one episode ended as diverged, the run went on
    assert diverged[0]["fell"] == 0 and diverged[0]["reached_goal"] == 0 and diverged[0]["steps"] <= 12
    assert all(np.isfinite(r["return"]) for r in records)
    logged = (tmp_path / "metrics" / "scalars" / "train" / "diverged_episodes.csv").read_text().splitlines()
    assert float(logged[-1].split(",")[-1]) == 1  # step,value: the CSV logger's rows


@pytest.mark.parametrize("algo", ["dqn", "ppo"])
def test_a_nan_loss_skips_the_update_and_never_reaches_the_weights(algo, tmp_path):
    extra = {"dqn": dict(frames_per_batch=32, learning_starts=32, batch_size=32, replay_size=64),
             "ppo": dict(frames_per_batch=32, minibatch_size=32, epochs=1)}[algo]
    summary = train(algo, layout="simple", total_frames=192, num_envs=4, time_limit=20, eval_episodes=1,
                    progress=False, media=False, run_dir=str(tmp_path), hooks=[Sabotage(nan_from=96)], **extra)
    assert summary["frames"] == 192
    state = load_checkpoint(tmp_path)
    skipped = state["updater"]["skipped"]
    assert skipped >= 3  # every update after the sabotage
    for module in state["modules"].values():
        for value in module.values():
            assert not torch.is_tensor(value) or not value.is_floating_point() or torch.isfinite(value).all()
    logged = (tmp_path / "metrics" / "scalars" / "train" / "skipped_updates.csv").read_text().splitlines()
    assert float(logged[-1].split(",")[-1]) == skipped


def test_a_full_disk_at_checkpoint_time_is_a_clear_error_and_the_last_checkpoint_stays(tmp_path, monkeypatch):
    train("q", layout="simple", total_frames=64, num_envs=4, time_limit=8, eval_episodes=1, progress=False,
          media=False, run_dir=str(tmp_path))
    before = (tmp_path / "checkpoints" / "last.pt").read_bytes()

    def no_space(obj, f, *args, **kwargs):
        with open(f, "wb") as out:
            out.write(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", no_space)
    with pytest.raises(SystemExit, match=r"error: cannot write checkpoint .*No space left on device.*the previous "
                                         r"one is intact"):
        train_from_cli(get_algorithm("q").default_config(), [f"resume={tmp_path}", "total_frames=128",
                                                             "eval_every=32"])
    assert (tmp_path / "checkpoints" / "last.pt").read_bytes() == before
    assert not list((tmp_path / "checkpoints").glob("*.tmp"))
    monkeypatch.undo()
    assert load_checkpoint(tmp_path)["counters"]["frames"] == 64
