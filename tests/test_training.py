"""Recipes end to end on tiny budgets, resume, config errors, the registry and checkpoints."""

import csv
import importlib.util
import json
from pathlib import Path

import pytest

from guidedog.algorithms import Algorithm, available, get_algorithm, register
from guidedog.config import ConfigError, apply_overrides, help_text, parse_cli
from guidedog.training import train, train_from_cli
from guidedog.training.checkpoint import CheckpointError, load_checkpoint

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
TINY = ["num_envs=4", "time_limit=25", "eval_episodes=2", "progress=false", "media=false"]
PER_ALGO = {"q": ["total_frames=200"], "dqn": ["total_frames=256", "frames_per_batch=32", "learning_starts=64",
                                               "batch_size=32", "replay_size=1000"],
            "ppo": ["total_frames=256", "frames_per_batch=128", "minibatch_size=64", "epochs=1"]}


def load_recipe(name):
    spec = importlib.util.spec_from_file_location(name, RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("name", ["q_simple", "q_dynamic", "dqn_simple", "dqn_dynamic", "ppo_simple",
                                  "ppo_dynamic"])
def test_recipe_runs_end_to_end(name, tmp_path):
    recipe = load_recipe(name)
    algo = recipe.defaults.algorithm
    summary = train_from_cli(recipe.defaults, [*TINY, *PER_ALGO[algo], f"run_dir={tmp_path}"])
    assert summary["frames"] >= int(PER_ALGO[algo][0].split("=")[1])
    for item in ("config.json", "episodes.csv", "evaluations.csv", "summary.json", "checkpoints/last.pt",
                 "checkpoints/best.pt", "plots/reward.png"):
        assert (tmp_path / item).exists(), item
    assert json.loads((tmp_path / "config.json").read_text())["layout"] == recipe.defaults.layout
    episodes = rows(tmp_path / "episodes.csv")
    assert episodes and episodes[0]["algorithm"] == algo
    assert 0.0 <= summary["final_greedy_eval"]["success_rate"] <= 1.0


def test_run_writes_media(tmp_path):
    summary = train("q", layout="simple", total_frames=100, num_envs=4, time_limit=15, eval_episodes=1,
                    progress=False, run_dir=str(tmp_path))
    assert (tmp_path / "trajectory.png").stat().st_size > 1000
    assert (tmp_path / "greedy.gif").stat().st_size > 1000
    import imageio.v3 as iio

    frames = iio.imread(tmp_path / "greedy.gif", index=None)
    # the top-down camera sees the whole arena: floor and walls everywhere, no black void
    assert (frames.max(axis=-1) < 20).mean() < 0.05
    assert summary["greedy_episode"]["steps"] <= 15


def test_resume_continues_frames_and_records(tmp_path):
    args = [*TINY, *PER_ALGO["dqn"], f"run_dir={tmp_path}"]
    recipe = load_recipe("dqn_simple")
    first = train_from_cli(recipe.defaults, args)
    n_rows = len(rows(tmp_path / "episodes.csv"))
    with pytest.raises(SystemExit, match="resume="):
        train_from_cli(recipe.defaults, args)  # never overwrites a finished run
    second = train_from_cli(recipe.defaults, [*TINY, *PER_ALGO["dqn"][1:], "total_frames=512",
                                              f"resume={tmp_path}"])
    assert first["frames"] == 256 and second["frames"] == 512
    records = rows(tmp_path / "episodes.csv")
    assert len(records) > n_rows
    numbers = [int(r["episode"]) for r in records]
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
    assert int(records[-1]["frames"]) > 256


def test_config_overrides_and_errors():
    cfg = get_algorithm("dqn").default_config()
    new = apply_overrides(cfg, ["total_frames=1e4", "hidden=[32,16]", "double_dqn=false", "lr=0.001"])
    assert new.total_frames == 10_000 and new.hidden == (32, 16) and new.double_dqn is False and new.lr == 1e-3
    with pytest.raises(ConfigError, match="unknown config key 'totl_frames'; did you mean total_frames"):
        apply_overrides(cfg, ["totl_frames=5"])
    with pytest.raises(ConfigError, match="'num_envs': expected int, got 'many'"):
        apply_overrides(cfg, ["num_envs=many"])
    with pytest.raises(ConfigError, match="expected key=value"):
        apply_overrides(cfg, ["total_frames"])
    assert "eval_every" in help_text(cfg) and "replay_size" in help_text(cfg)
    with pytest.raises(SystemExit):
        parse_cli(cfg, ["--help"])
    with pytest.raises(SystemExit, match="unknown config key"):
        parse_cli(cfg, ["nope=1"])


def test_registry_and_plugins():
    assert {"q", "dqn", "ppo"} <= set(available())
    with pytest.raises(KeyError, match="unknown algorithm 'dqm'; did you mean dqn"):
        get_algorithm("dqm")
    dqn = get_algorithm("dqn")
    plugin = Algorithm("dqn_plugin_test", dqn.config_cls, dqn.build, dqn.transforms, "off_policy")
    register(plugin)
    assert get_algorithm("dqn_plugin_test") is plugin
    with pytest.raises(ValueError, match="already registered"):
        register(Algorithm("dqn_plugin_test", dqn.config_cls, dqn.build, dqn.transforms, "off_policy"))
    with pytest.raises(ValueError, match="family"):
        Algorithm("x", dqn.config_cls, dqn.build, dqn.transforms, "evolutionary")


def test_corrupt_and_mismatched_checkpoints(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(bad, modules={}, optimizers={}, expect={})
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt", modules={}, optimizers={}, expect={})
    train("q", layout="simple", total_frames=40, num_envs=4, time_limit=10, eval_episodes=1, progress=False,
          media=False, run_dir=str(tmp_path / "q"))
    with pytest.raises(CheckpointError, match="algorithm='q', not 'dqn'"):
        load_checkpoint(tmp_path / "q", modules={}, optimizers={}, expect={"algorithm": "dqn"})


def test_episode_budget_stops_the_run(tmp_path):
    summary = train("q", layout="simple", total_frames=100_000, max_episodes=3, num_envs=4, time_limit=10,
                    eval_episodes=1, progress=False, media=False, run_dir=str(tmp_path))
    assert 3 <= summary["episodes"] < 3 + 4  # stops in the batch that finished the third episode
    assert summary["frames"] < 100_000


def test_train_time_limit_shortens_training_episodes_only(tmp_path):
    summary = train("q", layout="simple", total_frames=64, num_envs=4, time_limit=10, train_time_limit=4,
                    eval_episodes=1, progress=False, media=False, run_dir=str(tmp_path))
    steps = {int(r["steps"]) for r in rows(tmp_path / "episodes.csv")}
    assert steps == {4}  # 16 steps per env: four 4-step training episodes each
    assert summary["final_greedy_eval"]["steps"] == 10  # evaluation keeps the full time_limit
    with pytest.raises(ValueError, match="train_time_limit"):
        train("q", layout="simple", total_frames=8, num_envs=4, train_time_limit=-1, progress=False, media=False,
              run_dir=str(tmp_path / "bad"))


def test_tabular_q_with_replay_updates_online_and_from_replay(tmp_path, monkeypatch):
    from guidedog.objectives import TabularQLoss

    sizes = []
    original = TabularQLoss.forward

    def counting(self, td):
        sizes.append(td.numel())
        return original(self, td)

    monkeypatch.setattr(TabularQLoss, "forward", counting)
    train("q", layout="simple", total_frames=40, num_envs=2, time_limit=10, eval_episodes=1, progress=False,
          media=False, run_dir=str(tmp_path / "online"), replay_size=0)
    assert sizes == [2] * 20  # one update per collected batch of 2 transitions
    sizes.clear()
    train("q", layout="simple", total_frames=40, num_envs=2, time_limit=10, eval_episodes=1, progress=False,
          media=False, run_dir=str(tmp_path / "replay"), replay_size=100, batch_size=8, updates_per_batch=3)
    assert sizes == [2, 8, 8, 8] * 20  # the fresh batch, then 3 replayed minibatches


@pytest.mark.parametrize("cells", ["route", "free"])
def test_curriculum_cells_choose_where_curriculum_starts_lie(cells):
    import numpy as np

    from guidedog.envs import resolve_layout
    from guidedog.training.run import build_env

    algo = get_algorithm("ppo")
    cfg = algo.config_cls(layout="simple", curriculum_start=1.0, curriculum_end=1.0, curriculum_cells=cells)
    layout = resolve_layout("simple")
    env = build_env(cfg, algo, layout, 24, 0, curriculum=True)
    starts = env.reset()["gps"].numpy()
    route = layout.centred(layout.shortest_path())
    off_route = np.linalg.norm(starts[:, None] - route[None], axis=-1).min(-1) > 0.4
    assert off_route.any() == (cells == "free")  # free: side passages too; route: only the A* route's cells
    env.close()
    cfg.curriculum_cells = "anywhere"
    with pytest.raises(ValueError, match="curriculum_cells"):
        build_env(cfg, algo, layout, 1, 0, curriculum=True)
