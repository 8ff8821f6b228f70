"""init_from: a new run starts from another run's weights (fine-tuning the fast body's policy on the quadruped)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402

from guidedog.algorithms import get_algorithm  # noqa: E402
from guidedog.training import make_trainer, train  # noqa: E402
from guidedog.training.checkpoint import CheckpointError, load_checkpoint  # noqa: E402

TINY = dict(layout="simple", num_envs=4, time_limit=12, eval_every=0, eval_episodes=1, progress=False, media=False,
            frames_per_batch=64, minibatch_size=32)


def test_a_run_starts_from_another_runs_weights_on_another_body(tmp_path):
    source = tmp_path / "fast"
    train("ppo", total_frames=64, run_dir=str(source), body="fast", **TINY)
    weights = load_checkpoint(source)["modules"]["actor_critic"]
    cfg = get_algorithm("ppo").default_config(total_frames=64, run_dir=str(tmp_path / "quad"), init_from=str(source),
                                              body="quadruped", **TINY)
    trainer, folder = make_trainer(cfg)
    try:
        loaded = trainer.modules["actor_critic"].state_dict()  # built, not trained: the source's weights
        assert loaded.keys() == weights.keys()
        assert all(torch.equal(loaded[k], weights[k]) for k in weights)
    finally:
        folder.unlock()
    dqn = get_algorithm("dqn").default_config(total_frames=64, run_dir=str(tmp_path / "dqn"), init_from=str(source),
                                              layout="simple", num_envs=4, progress=False, media=False)
    with pytest.raises(CheckpointError, match="algorithm"):
        make_trainer(dqn)
