"""The batched TorchRL env: specs, N=1 equivalence with the dm_control task, auto-reset, reset distributions,
randomisation, clear errors, and the gymnasium adapter."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import guidedog.envs as ge
from guidedog.envs import Layout, Macro, ResetDistribution, make_env

CORRIDOR = """
##########
#S.......#
#........#
#.......G#
##########
"""


def corridor():
    return Layout.from_text(CORRIDOR, shape=(5, 10))


def test_check_env_specs_and_keys():
    env = make_env("dynamic", num_envs=3, seed=0)
    check_env_specs(env)
    assert env.batch_size == torch.Size([3])
    td = env.reset()
    for key in ("lidar", "gps", "heading", "gyro", "accelerometer", "upright", "velocity", "goal_vector", "touch",
                "geodesic_distance", "collision", "fell", "reached_goal", "timeout", "observation"):
        assert key in td.keys(), key
    assert td["observation"].shape == (3, env.sim.flat_size) and td["collision"].dtype == torch.bool
    assert env.action_spec.n == 4


def test_n1_reproduces_the_dm_control_task_step_for_step():
    env = ge.load("dynamic", seed=5)
    benv = make_env("dynamic", num_envs=1, seed=5)
    ts, td = env.reset(), benv.reset()
    assert np.allclose(ts.observation["gps"], td["gps"][0].numpy(), atol=1e-6)
    actions = np.random.default_rng(1).integers(0, 4, size=40)
    sim = benv.sim
    for a in actions:
        ts = env.step(a)
        obs = sim.step(np.array([a]))
        assert np.array_equal(ts.observation["gps"], obs["gps"][0])
        assert np.array_equal(ts.observation["lidar"], obs["lidar"][0])
        for key in ("collision", "fell", "reached_goal", "timeout"):
            assert ts.observation[key][0] == obs[key][0, 0], key
        assert ts.reward == pytest.approx(obs["reward"][0, 0])
        assert np.array_equal(env.physics.data.ptr.qpos[env.task._index.ped_qpos], sim.pedestrian_positions[0])
        if ts.last():
            break


def test_auto_reset_only_resets_done_sub_envs():
    env = make_env(corridor(), num_envs=3, seed=0)
    td = env.reset()
    for _ in range(3):
        td["action"] = torch.full((3,), int(Macro.FORWARD))
        _, td = env.step_and_maybe_reset(td)
    gps_before = td["gps"].clone()
    # teleport robot 1 onto the goal: its next step terminates it
    sim = env.sim
    sim.place_robot([1], sim.layout.goal_xy, yaw=0.0)
    td["action"] = torch.full((3,), int(Macro.WAIT))
    stepped, td = env.step_and_maybe_reset(td)
    done = stepped["next", "done"].reshape(-1)
    assert done.tolist() == [False, True, False]
    assert stepped["next", "reached_goal"].reshape(-1).tolist() == [False, True, False]
    assert sim.steps.tolist() == [4, 0, 4]
    assert torch.allclose(td["gps"][1], torch.tensor(sim.layout.start_xy, dtype=torch.float32), atol=0.05)
    assert torch.allclose(td["gps"][[0, 2]], gps_before[[0, 2]], atol=0.05)  # waited in place, not reset


def test_reset_distributions():
    layout = ge.Layout.builtin("simple")
    env = make_env(layout, num_envs=8, seed=0, reset=ResetDistribution("route", probability=1.0))
    td = env.reset()
    start = torch.tensor(layout.start_xy, dtype=torch.float32)
    assert (td["gps"] - start).norm(dim=-1).max() > 0.5  # some start elsewhere
    route = torch.tensor(layout.centred(layout.shortest_path()), dtype=torch.float32)
    assert torch.cdist(td["gps"], route).min(dim=1).values.max() < 0.15  # every start is on the route
    env.reset_distribution.probability = 0.0  # anneal the curriculum to the fixed start
    td = env.reset()
    assert (td["gps"] - start).norm(dim=-1).max() < 0.05
    band = make_env(layout, num_envs=8, seed=1, reset={"mode": "band", "band": (1.0, 2.0)})
    d = band.reset()["geodesic_distance"].reshape(-1)
    # starts are cells of the band, moved off walls by up to a quarter cell: within one cell of the band
    assert ((d >= 0.5) & (d <= 2.5)).all() and ((d >= 1.0) & (d <= 2.0)).float().mean() > 0.5
    with pytest.raises(ValueError, match="reset mode"):
        ResetDistribution("teleport")
    with pytest.raises(ValueError, match="no free cell"):
        make_env(layout, reset={"mode": "band", "band": (90.0, 99.0)}).reset()


def test_randomisation_is_per_env_and_seeded():
    env = make_env(corridor(), num_envs=3, seed=0, randomisation={"friction": (0.5, 1.5)})
    env.reset()
    friction = env.sim.batch.expand("geom_friction")[:, 0, 0]
    assert len(set(np.round(friction, 6))) == 3
    again = make_env(corridor(), num_envs=3, seed=0, randomisation={"friction": (0.5, 1.5)})
    again.reset()
    assert np.array_equal(again.sim.batch.expand("geom_friction")[:, 0, 0], friction)


def test_same_seed_same_rollout_and_seed_changes_it():
    def run(seed):
        env = make_env("dynamic", num_envs=2, seed=seed)
        torch.manual_seed(0)
        return env.rollout(8, break_when_any_done=False)["next", "observation"]

    a, b, c = run(3), run(3), run(4)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_clear_errors():
    with pytest.raises(ValueError, match="num_envs"):
        make_env(corridor(), num_envs=0)
    with pytest.raises(TypeError, match="unknown world option"):
        make_env(corridor(), speed=3)
    env = make_env(corridor(), num_envs=2)
    env.reset()
    with pytest.raises(ValueError, match="macro indices"):
        env.sim.step(np.array([0, 9]))
    with pytest.raises(ValueError, match="expected 2 actions"):
        env.sim.step(np.array([0]))


def test_gymnasium_adapter_passes_the_checker():
    from gymnasium.utils.env_checker import check_env

    for env_id in ("GuideDog/Simple-v0", "GuideDog/Dynamic-v0"):
        env = gym.make(env_id)
        check_env(env.unwrapped, skip_render_check=True)
        assert env.action_space == gym.spaces.Discrete(4)
    env = gym.make("GuideDog/Simple-v0")
    obs, info = env.reset(seed=0)
    obs2, _ = env.reset(seed=0)
    assert np.array_equal(obs, obs2) and obs.shape == env.observation_space.shape
    obs, reward, terminated, truncated, info = env.step(int(Macro.FORWARD))
    assert set(info["events"]) == {"collision", "fell", "reached_goal", "timeout"}
    with pytest.raises(ValueError, match="Discrete"):
        env.unwrapped.step(5)


def test_episode_statistics_remember_the_start_distance_for_spl():
    from torchrl.envs import TransformedEnv

    from guidedog.logging.records import spl

    layout = ge.Layout.builtin("simple")
    env = TransformedEnv(make_env(layout, num_envs=4, seed=0, reset={"mode": "route"}), ge.EpisodeStatistics())
    td = env.reset()
    start = td["geodesic_distance"].clone()
    assert (start < layout.shortest_path_length() - 0.5).any()  # curriculum starts nearer the goal
    td = env.rand_step(td)
    assert torch.equal(td["next", "episode", "start_distance"], start)
    # SPL of an episode that walked exactly its own shortest route is 1, whatever the fixed start's length
    assert spl(1.0, float(start[0]), float(start[0])) == 1.0


def test_gymnasium_render_shows_the_arena():
    env = gym.make("GuideDog/Simple-v0", render_mode="rgb_array", render_size=96)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (96, 96, 3)
    assert (frame.max(axis=-1) < 20).mean() < 0.05  # the top-down camera sees floor and walls, no black void
    env.close()
