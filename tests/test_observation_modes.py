"""Observation modes (issue 15): "gps", "map_free", "route_hint", and the route hint itself."""

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from torchrl.envs import TransformedEnv  # noqa: E402

import guidedog.envs as ge  # noqa: E402
from guidedog.algorithms import get_algorithm  # noqa: E402
from guidedog.config import ConfigError  # noqa: E402
from guidedog.envs import FlatObservation, Layout  # noqa: E402
from guidedog.envs.flat import OBSERVATION_MODES  # noqa: E402

# An L: east along the top corridor, then south down the right-hand one to G.
RECIPE = str(Path(__file__).resolve().parents[1] / "recipes" / "ppo_generalise.py")
ELL = Layout.from_text("""
##########
#S.......#
#........#
#######..#
#######..#
#######..#
#######.G#
##########
""", shape=(8, 10), name="ell")


def test_the_hint_points_down_the_route_and_round_the_corner():
    east = ELL.route_hint(ELL.cell_to_world((1, 2)), 0.0)  # facing east in the top corridor
    assert east[0] > 0.9 and abs(east[1]) < 0.45  # ahead, towards the corridor's centre line
    south = ELL.route_hint(ELL.cell_to_world((4, 7)), 0.0)  # in the right-hand corridor, facing east
    np.testing.assert_allclose(south, [0.0, -1.0], atol=0.45)  # the route runs south: to the robot's right
    corner = ELL.route_hint(ELL.cell_to_world((1, 7)), 0.0)  # at the bend: the hint already turns south
    assert corner[1] < -0.5
    facing_west = ELL.route_hint(ELL.cell_to_world((1, 2)), np.pi)  # the robot's frame: the route is behind it
    assert facing_west[0] < -0.9
    np.testing.assert_allclose(np.linalg.norm(ELL.route_hint(ELL.centred([(1, 3), (5, 8)]), np.zeros(2)), axis=-1),
                               1.0)
    assert np.allclose(ELL.route_hint_points(1.0)[ELL.goal], ELL.goal_xy)  # from the goal: the goal


def test_route_hint_agrees_between_the_batched_and_dm_control_worlds():
    sim = ge.BatchedSimulator("dynamic", num_envs=1, seed=2, route_hint_lookahead=1.5)
    env = ge.load("dynamic", seed=2, route_hint_lookahead=1.5)
    obs, ts = sim.reset(), env.reset()
    for action in (0, 0, 1, 0, 2, 0):
        obs, ts = sim.step(np.array([action])), env.step(action)
        np.testing.assert_array_equal(obs["route_hint"][0], ts.observation["route_hint"])
    with pytest.raises(ValueError, match="route_hint_lookahead"):
        ge.BatchedSimulator("simple", route_hint_lookahead=-1.0)


@pytest.mark.parametrize("mode, size", [("gps", 50), ("map_free", 46), ("route_hint", 48)])
def test_each_mode_packs_its_keys(mode, size):
    env = TransformedEnv(ge.make_env("simple", num_envs=2, seed=0), FlatObservation(OBSERVATION_MODES[mode]))
    td = env.reset()
    assert td["observation"].shape == (2, size)
    assert ("gps" in OBSERVATION_MODES[mode]) == (mode == "gps")
    cfg = get_algorithm("ppo").default_config(observation_mode=mode)
    assert cfg.observation_keys == OBSERVATION_MODES[mode]


def test_mode_and_keys_that_disagree_are_a_one_line_error():
    with pytest.raises(ConfigError, match="'observation_mode' .* and 'observation_keys' .* disagree"):
        get_algorithm("ppo").default_config(observation_mode="map_free", observation_keys=("gps", "lidar"))


def test_a_mode_overrides_the_keys_another_mode_set():
    from guidedog.config import apply_overrides

    cfg = get_algorithm("ppo").default_config(observation_mode="route_hint")  # as recipes/ppo_generalise.py
    assert apply_overrides(cfg, ["observation_mode=map_free"]).observation_keys == OBSERVATION_MODES["map_free"]
    handler = get_algorithm("ppo").default_config(observation_mode="route_hint", handler=True)
    assert apply_overrides(handler, ["observation_mode=map_free"]).observation_keys[:len(OBSERVATION_MODES[
        "map_free"])] == OBSERVATION_MODES["map_free"]
    with pytest.raises(ConfigError, match="disagree"):  # keys given by hand still disagree with a mode
        apply_overrides(cfg, ["observation_mode=map_free", "observation_keys=[lidar,gps]"])


def test_train_mazes_gives_each_sub_env_a_generated_training_maze():
    from guidedog.envs import mazes
    from guidedog.training.envs import training_mazes, world_options

    cfg = get_algorithm("ppo").default_config(train_mazes=5, maze_pedestrians=1, body="fast", seed=3)
    options = world_options(cfg, curriculum=False, training=True)
    assert [m.name for m in options["layouts"]] == [m.name for m in training_mazes(3, 5, 1)]
    held_out = {m.to_text() for name in mazes.HELDOUT_SETS for m in mazes.heldout(name)}
    assert not held_out & {m.to_text() for m in options["layouts"]}
    assert all(len(m.pedestrians) == 1 for m in options["layouts"])
    assert "layouts" not in world_options(cfg, curriculum=False, training=False)  # evaluations stay on layout
    env = ge.make_env(num_envs=4, seed=0, **options)
    env.reset()
    assert len({e.maze.name for e in env.sim.episode_layouts}) > 1


@pytest.mark.parametrize("recipe, tiny_learner, mode, recurrent", [
    ("ppo_generalise", ["minibatch_size=64"], "route_hint", ""),
    ("ppo_map_free", ["minibatch_size=64"], "map_free", "lstm"),
    ("dqn_generalise", ["learning_starts=64", "batch_size=32", "updates_per_batch=2", "replay_size=1000"],
     "route_hint", ""),
])
def test_the_generalisation_recipes_train_and_resume_at_tiny_size(tmp_path, monkeypatch, recipe, tiny_learner, mode,
                                                                  recurrent):
    import json
    import runpy
    import sys

    path = str(Path(RECIPE).with_name(f"{recipe}.py"))
    run_dir = tmp_path / "gen"
    tiny = ["train_mazes=3", "maze_pedestrians=1", "num_envs=4", "frames_per_batch=256", *tiny_learner,
            "eval_every=0", "eval_episodes=1", "time_limit=20", "media=false", "progress=false"]
    monkeypatch.setattr(sys, "argv", [f"{recipe}.py", *tiny, "total_frames=256", f"run_dir={run_dir}"])
    runpy.run_path(path, run_name="__main__")
    monkeypatch.setattr(sys, "argv", [f"{recipe}.py", f"resume={run_dir}", "total_frames=512"])
    runpy.run_path(path, run_name="__main__")
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["body"] == "fast" and cfg["observation_mode"] == mode and cfg["train_mazes"] == 3
    assert cfg.get("recurrent", "") == recurrent  # DQN's config has no such key
    assert cfg["algorithm"] == recipe.split("_")[0] and cfg["arcs"] is True
    assert json.loads((run_dir / "summary.json").read_text())["frames"] >= 512


def test_frame_stack_gives_the_network_the_last_n_observations_restarted_at_each_episode():
    """frame_stack=3 (TorchRL's CatFrames after the flat observation): at a reset the first observation fills
    all three slots; each step shifts them, the newest last; a sub-env whose episode ended starts over while the
    others go on. The networks built from the env's specs read the 3x wider vector; tabular Q refuses the key."""
    import torch
    from torchrl.envs import Compose

    ppo = get_algorithm("ppo")
    cfg = ppo.default_config(layout="simple", body="fast", frame_stack=3, time_limit=4)
    layout = ge.resolve_layout("simple")
    flat = TransformedEnv(ge.make_env(layout, num_envs=3, seed=0, body="fast", time_limit=4),
                          Compose(FlatObservation(cfg.observation_keys)))
    env = TransformedEnv(ge.make_env(layout, num_envs=3, seed=0, body="fast", time_limit=4),
                         Compose(*ppo.transforms(cfg, layout)))
    width = flat.observation_spec["observation"].shape[-1]
    assert env.observation_spec["observation"].shape == (3, 3 * width)
    td, plain = env.reset(), flat.reset()
    env.base_env.sim.steps[:] = flat.base_env.sim.steps[:] = [0, 1, 2]  # the episodes end at different steps
    history = [plain["observation"]] * 3
    for _ in range(6):
        assert torch.equal(td["observation"], torch.cat(history, -1))
        td["action"] = plain["action"] = torch.tensor([0, 1, 0])
        stepped, td = env.step_and_maybe_reset(td)
        was, plain = flat.step_and_maybe_reset(plain)
        done = was["next", "done"].reshape(3)
        assert torch.equal(stepped["next", "done"].reshape(3), done)
        history = [torch.where(done[:, None], plain["observation"], h) for h in history[1:]] + [plain["observation"]]
    assert done.any() and not done.all()
    assert ppo.build(cfg, env).greedy(env.reset())["action"].shape == (3,)
    with pytest.raises(ConfigError, match="config key 'frame_stack'"):
        get_algorithm("q").default_config(frame_stack=2)


def test_the_map_free_and_route_hint_recipes_default_to_different_run_folders():
    from guidedog.training.run import default_run_dir

    ppo = get_algorithm("ppo")
    hint = ppo.default_config(train_mazes=1000, body="fast", observation_mode="route_hint")
    free = ppo.default_config(train_mazes=1000, body="fast", observation_mode="map_free", recurrent="lstm")
    assert default_run_dir(hint).name == "ppo_mazes1000_s0_fast"  # as every route-hint run before
    assert default_run_dir(free).name == "ppo_mazes1000_s0_fast_map_free"
