"""The handler in training and evaluation (issue 16): config keys, the reward terms, episode statistics and team
success, records, the recipe, `guidedog eval RUN handler=on` of a policy trained without one, the benchmark."""

import json
import math
import runpy
import subprocess
import sys

import numpy as np
import pytest
import torch
from run_checks import rows  # tests/run_checks.py
from scripts import ROOT, load_benchmark, load_recipe  # tests/scripts.py
from tensordict import TensorDict

from guidedog.algorithms.ppo import PPOConfig
from guidedog.cli import main
from guidedog.config import ConfigError, apply_overrides
from guidedog.envs import make_env
from guidedog.envs.flat import DEFAULT_OBSERVATION_KEYS, HANDLER_OBSERVATION_KEYS, OBSERVATION_MODES
from guidedog.envs.transforms import EpisodeStatistics, HandlerReward
from guidedog.training import train, train_from_cli
from guidedog.training.envs import world_options

TINY = ["num_envs=4", "time_limit=25", "eval_episodes=2", "progress=false", "media=false", "total_frames=256",
        "frames_per_batch=128", "minibatch_size=64", "epochs=1", "curriculum_start=0.9", "curriculum_end=0.5",
        "curriculum_frames=100", "average_from=128"]  # the recipe averages the second half's weights



def test_handler_keys_turn_it_on_and_keep_every_other_observation_as_it_was():
    off = PPOConfig()
    assert off.observation_keys == DEFAULT_OBSERVATION_KEYS and "handler" not in world_options(off, False)
    on = apply_overrides(PPOConfig(), ["handler=on", "handler_length=0.9", "handler_side=right"])
    assert on.observation_keys == DEFAULT_OBSERVATION_KEYS + HANDLER_OBSERVATION_KEYS
    options = world_options(on, False)
    assert options["handler"] is True and options["handler_length"] == 0.9 and options["handler_side"] == "right"
    mode = apply_overrides(PPOConfig(), ["handler=on", "observation_mode=route_hint"])
    assert mode.observation_keys == OBSERVATION_MODES["route_hint"] + HANDLER_OBSERVATION_KEYS
    assert apply_overrides(mode, []).observation_keys == mode.observation_keys  # saved and read back: the same
    # a policy trained without the handler, evaluated with it, keeps its observation
    assert off.with_handler().handler and off.with_handler().observation_keys == off.observation_keys


@pytest.mark.parametrize("override, message", [
    ("handler_length=-1", "config key 'handler_length' must be a number in [0.3, 3], got -1.0"),
    ("handler_side=above", "config key 'handler_side': expected one of behind | left | right"),
    ("handler_lenght=1", "unknown config key 'handler_lenght'; did you mean handler_length"),
    ("handler=maybe", "config key 'handler'"),
])
def test_a_bad_handler_key_is_a_one_line_config_error(override, message):
    with pytest.raises(ConfigError) as e:
        apply_overrides(PPOConfig(), ["handler=on", override])
    assert message in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="'handler_collision_reward' needs handler=on"):
        apply_overrides(PPOConfig(), ["handler_collision_reward=-1"])
    with pytest.raises(ConfigError, match="'handler_near_miss_reward' needs handler=on"):
        apply_overrides(PPOConfig(), ["handler_near_miss_reward=-0.1"])


def test_the_reward_terms_and_the_team_statistics():
    env = make_env("dynamic", num_envs=2, seed=0, handler=True, body="fast")
    td = env.reset()
    stats = EpisodeStatistics(handler=True)
    next_td = TensorDict({
        "reward": torch.zeros(2, 1), "handler_collision": torch.tensor([[True], [False]]),
        "handler_clearance": torch.tensor([[0.05], [0.5]], dtype=torch.float64),
        "harness_tension": torch.tensor([[0.2], [0.0]], dtype=torch.float64),
        "near_miss": torch.tensor([[False], [True]])}, batch_size=[2])
    out = HandlerReward(collision=-1.0, clearance=-2.0, margin=0.3, tension=-0.5, near_miss=-0.1)._step(
        td, next_td.clone())
    np.testing.assert_allclose(out["reward"].numpy()[:, 0], [-1 - 2 * 0.25 - 0.5 * 0.2, -0.1], rtol=1e-6)
    # the arrival term pays only where the dog reached the goal with its handler near it
    arrived = next_td.clone().update({"reached_goal": torch.tensor([[True], [True]]),
                                      "handler_at_goal": torch.tensor([[False], [True]])})
    out = HandlerReward(arrival=5.0)._step(td, arrived)
    np.testing.assert_allclose(out["reward"].numpy()[:, 0], [0.0, 5.0])
    with pytest.raises(KeyError, match="handler_at_goal"):
        HandlerReward(arrival=5.0)._step(td, next_td.clone().update({"reached_goal": torch.ones(2, 1).bool()}))
    # the statistics through a real rollout: counts of the handler's events, team arrival only with the goal
    tenv = env.append_transform(stats)
    td = tenv.reset()
    for name in EpisodeStatistics.HANDLER_STATS:
        assert ("episode", name) in td.keys(True), name
    rollout = tenv.rollout(30, break_when_any_done=False)
    last = rollout["next", "episode"][:, -1]
    collisions = rollout["next", "handler_collision"].sum(dim=1).float()
    assert torch.equal(last["handler_collisions"].reshape(-1), collisions.reshape(-1))
    assert torch.all(last["handler_path_length"] >= 0) and torch.all(last["team_arrived"] == 0)  # nobody arrived
    peak = rollout["next", "harness_tension"].amax(dim=1).float().reshape(-1)
    assert torch.all(last["peak_tension"].reshape(-1) >= peak - 1e-6)


def test_the_recipe_composes_the_same_run_as_train_and_resumes(tmp_path):
    recipe = load_recipe("ppo_handler")
    trainer = recipe.main([*TINY, f"run_dir={tmp_path / 'recipe'}"])
    summary = train_from_cli(PPOConfig(**recipe.DEFAULTS), [*TINY, f"run_dir={tmp_path / 'train'}"])
    assert trainer.frames == summary["frames"] >= 256
    recipe_rows, train_rows = rows(tmp_path / "recipe" / "episodes.csv"), rows(tmp_path / "train" / "episodes.csv")
    assert recipe_rows and recipe_rows == train_rows
    assert {"team_success", "handler_collisions", "near_misses", "handler_smoothness", "peak_tension"} <= \
        set(recipe_rows[0])
    final = summary["final_greedy_eval"]
    assert 0.0 <= final["team_success_rate"] <= final["success_rate"] <= 1.0 and "handler_collisions" in final
    saved = json.loads((tmp_path / "recipe" / "config.json").read_text())
    assert saved["handler"] is True and saved["handler_clearance_reward"] == -1.0
    assert list(saved["observation_keys"])[-5:] == ["handler_clearance", *HANDLER_OBSERVATION_KEYS]
    again = recipe.main([f"resume={tmp_path / 'recipe'}", "total_frames=384"])
    assert again.frames >= 384


@pytest.fixture(scope="module")
def plain_run(tmp_path_factory):
    """A PPO policy trained without the handler (the baseline row's kind of run)."""
    folder = tmp_path_factory.mktemp("plain")
    train("ppo", layout="dynamic", run_dir=str(folder), num_envs=4, time_limit=20, eval_episodes=1, progress=False,
          media=False, total_frames=128, frames_per_batch=128, minibatch_size=64, epochs=1)
    return folder


def test_eval_with_the_handler_of_a_policy_trained_without_it(plain_run, capsys):
    main(["eval", str(plain_run), "handler=on", "episodes=3", "seed=5", "num_envs=3"])
    printed = capsys.readouterr().out
    assert "team success" in printed and "(quadruped, handler)" in printed
    result = json.loads((plain_run / "eval" / "dynamic_handler_last_s5.json").read_text())
    assert result["handler"] is True and result["episodes"] == 3
    assert 0.0 <= result["team_success_rate"] <= result["success_rate"]
    assert math.isfinite(result["handler_min_clearance"]) and result["peak_tension"] >= 0
    main(["eval", str(plain_run), "episodes=2", "seed=5", "num_envs=2"])  # without: today's numbers, no team
    assert "team success" not in capsys.readouterr().out


def test_contacts_counts_the_handler_collisions_that_eval_counts(tmp_path, capsys):
    """benchmarks/contacts.py --handler plays the same greedy episodes as `guidedog eval RUN` (the same seeds), so
    its per-episode handler collision macros average to eval's handler_collisions; a handler too broad for the
    start room (0.45 m) makes sure there are some."""
    folder = tmp_path / "broad"
    train("ppo", layout="dynamic", run_dir=str(folder), num_envs=2, time_limit=30, eval_episodes=1, progress=False,
          media=False, total_frames=64, frames_per_batch=64, minibatch_size=32, epochs=1, body="fast", handler=True,
          handler_radius=0.45, handler_length=1.0)
    main(["eval", str(folder), "episodes=2", "num_envs=2"])
    capsys.readouterr()
    result = json.loads(next((folder / "eval").glob("*.json")).read_text())
    load_benchmark("contacts").main([str(folder), "--handler", "--episodes", "2", "--detail"])
    printed = capsys.readouterr().out
    counts = json.loads(printed.split("per episode: ")[1].split(";")[0])
    assert len(counts) == 2 and sum(counts) > 0
    assert np.mean(counts) == pytest.approx(result["handler_collisions"])
    assert printed.count("\nepisode ") == sum(counts)  # --detail: one line per handler collision macro


def test_a_handler_run_has_media_and_handler_off_for_it_is_a_one_line_error(tmp_path):
    folder = tmp_path / "h"
    train("ppo", layout="simple", run_dir=str(folder), num_envs=2, time_limit=10, eval_episodes=1, progress=False,
          media=True, total_frames=64, frames_per_batch=64, minibatch_size=32, epochs=1, handler=True)
    assert (folder / "trajectory.png").stat().st_size > 1000 and (folder / "greedy.gif").is_file()  # both paths
    out = subprocess.run([sys.executable, "-m", "guidedog.cli", "eval", str(folder), "handler=off"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 1 and out.stderr.strip().splitlines()[-1].startswith("error: ")
    assert "trained with the handler" in out.stderr and "Traceback" not in out.stderr


def test_the_benchmark_trains_evaluates_and_tables_at_tiny_size(plain_run, tmp_path, monkeypatch):
    out = tmp_path / "bench"
    tiny = [k for k in TINY if not k.startswith("curriculum")]
    args = ["--seeds", "1", "--episodes", "2", "--out", str(out), "--baseline", str(plain_run), "--warmup-frames",
            "128", "--recipe", str(ROOT / "recipes" / "ppo_handler.py"), "--set", *tiny,
            "--finetune-set", "end_on=[handler_collision]"]
    monkeypatch.setenv("PYTHONPATH", str(ROOT))  # the recipe's process imports this checkout
    bench = runpy.run_path(str(ROOT / "benchmarks" / "handler.py"))
    assert bench["main"](args) == 0
    text = (out / "handler.md").read_text()
    assert "team_success_rate" in text and "baseline" in text and "ppo_handler" in text
    cached = json.loads((out / "ppo_handler_s0" / "eval" / "handler_benchmark.json").read_text())
    assert cached["last_2"]["episodes"] == 2 and "team_success_rate" in cached["last_2"]
    assert len(json.loads((out / "baseline.json").read_text())) == 2  # with and without the handler
    warmup = json.loads((out / "ppo_handler_s0_warmup" / "config.json").read_text())
    assert warmup["handler_collision_reward"] == 0 and warmup["total_frames"] == 128 and warmup["end_on"] == []
    assert warmup["average_from"] == 0  # the fine-tune starts from the warm-up's own last weights
    second = json.loads((out / "ppo_handler_s0" / "config.json").read_text())
    assert second["init_from"].endswith("_warmup") and second["end_on"] == ["handler_collision"]
    assert second["average_from"] == 128
    stamp = (out / "baseline.json").stat().st_mtime_ns
    assert bench["main"](args) == 0  # resumable: the finished run and its evaluations are read back
    assert (out / "baseline.json").stat().st_mtime_ns == stamp
