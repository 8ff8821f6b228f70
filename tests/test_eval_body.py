"""Evaluations walk ``eval_body`` (the quadruped by default) whatever body trained: what results count on."""

import json

import pytest

from guidedog.algorithms.dqn import DQNConfig
from guidedog.algorithms.ppo import PPOConfig
from guidedog.config import ConfigError
from guidedog.training import train
from guidedog.training.envs import evaluation_body, world_options
from guidedog.training.evaluation import evaluate_run


def test_training_walks_body_evaluations_walk_eval_body():
    cfg = PPOConfig(layout="dynamic")
    assert cfg.body == "fast" and cfg.eval_body == "quadruped"  # ppo's measured defaults
    assert world_options(cfg, curriculum=False, training=True)["body"] == "fast"
    assert world_options(cfg, curriculum=False, training=False)["body"] == "quadruped"


def test_same_keeps_the_training_body():
    cfg = PPOConfig(eval_body="same")
    assert evaluation_body(cfg) == "fast" and world_options(cfg, curriculum=False)["body"] == "fast"
    assert evaluation_body(DQNConfig(body="fast", eval_body="fast")) == "fast"
    assert evaluation_body(DQNConfig()) == "quadruped"


def test_a_fast_body_run_is_evaluated_on_the_quadruped(tmp_path):
    run = tmp_path / "run"
    train("ppo", total_frames=64, run_dir=str(run), layout="simple", num_envs=4, time_limit=8, eval_every=0,
          eval_episodes=1, progress=False, media=False, frames_per_batch=64, minibatch_size=32)
    assert json.loads((run / "config.json").read_text())["body"] == "fast"
    quadruped = evaluate_run(run, episodes=1)
    assert quadruped["body"] == "quadruped" and quadruped["json"].endswith("simple_last_s20000.json")
    fast = evaluate_run(run, episodes=1, body="fast")
    assert fast["body"] == "fast" and fast["json"].endswith("simple_fast_last_s20000.json")


def test_a_redefaulted_key_keeps_its_checks():
    assert PPOConfig().end_on == ("collision",) and DQNConfig().end_on == ()
    with pytest.raises(ConfigError, match="did you mean collision"):
        PPOConfig(end_on=("colision",))
    with pytest.raises(ConfigError, match="'body'"):
        PPOConfig(body="box")
