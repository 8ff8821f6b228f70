"""The batched TorchRL env: specs, keys only, N=1 equivalence with the dm_control task, auto-reset, reset
distributions and the "reset_probability" input, randomisation, clear errors, and the gymnasium adapter."""


import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

import guidedog.envs as ge
from guidedog.envs import BASIC_MACROS, EVENT_KEYS, FlatObservation, Layout, Macro, ResetDistribution, make_env
from guidedog.envs.handler import HANDLER_KEYS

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
                "geodesic_distance", "collision", "fell", "reached_goal", "timed_out", "reset_probability"):
        assert key in td.keys(), key
    assert "observation" not in td.keys() and "timeout" not in td.keys()  # named keys only, one spelling
    assert td["collision"].dtype == torch.bool and td["gps"].dtype == torch.float64  # the world's precision
    assert env.action_spec.n == BASIC_MACROS
    flat = TransformedEnv(env, FlatObservation())
    check_env_specs(flat)
    assert flat.reset()["observation"].shape == (3, 2 + 2 + 2 + 36 + 3 + 3 + 1 + 1)


def _old_flat_observation(values, max_range):
    """The flat vector as BatchedSimulator.flat_observation packed it before the world emitted keys only."""
    layout = (("gps", 1 / 5.0), ("heading", 1.0), ("goal_vector", 1 / 10.0), ("lidar", None), ("velocity", 1 / 0.5),
              ("gyro", 1 / 5.0), ("upright", 1.0), ("collision", 1.0))
    parts = [values[k] / max_range if scale is None else values[k] * scale for k, scale in layout]
    return np.concatenate(parts, axis=-1, dtype=np.float32)


def test_flat_observation_is_bit_identical_to_what_the_env_packed_before():
    env = make_env("dynamic", num_envs=4, seed=2, time_limit=15, reset={"mode": "band", "probability": 0.5})
    flat = TransformedEnv(env, FlatObservation())
    sim = env.sim

    def same(tensor):  # the old packing of the world's own values: the same float32 bits in the same order
        expected = _old_flat_observation(sim.observation(), sim.lidar_cfg.max_range)
        np.testing.assert_array_equal(tensor.numpy().view(np.uint32), expected.view(np.uint32))

    td = flat.reset()
    same(td["observation"])
    resets = 0
    for a in np.random.default_rng(0).integers(0, BASIC_MACROS, size=(40, 4)):
        td = flat.step(td.set("action", torch.from_numpy(a)))
        same(td["next", "observation"])
        td = step_mdp(td)
        resets += int(td["done"].any())
        td = flat.maybe_reset(td)
        same(td["observation"])
    assert resets >= 2  # auto-resets (partial) were checked too
    gym_env = ge.GuideDogGymEnv("dynamic", seed=2, time_limit=30)
    obs, _ = gym_env.reset(seed=2)
    np.testing.assert_array_equal(obs, _old_flat_observation(gym_env.sim.observation(), 4.0)[0])
    for a in (0, 0, 1, 3):
        obs = gym_env.step(a)[0]
        np.testing.assert_array_equal(obs, _old_flat_observation(gym_env.sim.observation(), 4.0)[0])


@pytest.mark.parametrize("options", [{}, {"handler": True}], ids=["today", "handler"])
def test_n1_reproduces_the_dm_control_task_step_for_step(options):
    env = ge.load("dynamic", seed=5, **options)
    benv = make_env("dynamic", num_envs=1, seed=5, **options)
    ts, td = env.reset(), benv.reset()
    assert np.allclose(ts.observation["gps"], td["gps"][0].numpy(), atol=1e-6)
    actions = np.random.default_rng(1).integers(0, BASIC_MACROS, size=40)
    sim = benv.sim
    for a in actions:
        ts = env.step(a)
        obs = sim.step(np.array([a]))
        assert np.array_equal(ts.observation["gps"], obs["gps"][0])
        assert np.array_equal(ts.observation["lidar"], obs["lidar"][0])
        for key in EVENT_KEYS:
            assert ts.observation[key][0] == obs[key][0, 0], key
        for key in HANDLER_KEYS if options else ():  # the handler's keys, bit for bit
            assert np.array_equal(ts.observation[key], obs[key][0].astype(float)), key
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
    assert torch.allclose(td["gps"][1], torch.tensor(sim.layout.start_xy, dtype=torch.float64), atol=0.05)
    assert torch.allclose(td["gps"][[0, 2]], gps_before[[0, 2]], atol=0.05)  # waited in place, not reset


def test_reset_distributions():
    layout = ge.Layout.builtin("simple")
    env = make_env(layout, num_envs=8, seed=0, reset=ResetDistribution("route", probability=1.0))
    td = env.reset()
    start = torch.tensor(layout.start_xy, dtype=torch.float64)
    assert (td["gps"] - start).norm(dim=-1).max() > 0.5  # some start elsewhere
    route = torch.tensor(layout.centred(layout.shortest_path()), dtype=torch.float64)
    assert torch.cdist(td["gps"], route).min(dim=1).values.max() < 0.15  # every start is on the route
    assert td["reset_probability"].tolist() == [[1.0]] * 8  # the probability in force
    env.reset_distribution.probability = 0.0  # the default when no "reset_probability" is given
    td = env.reset()
    assert (td["gps"] - start).norm(dim=-1).max() < 0.05 and td["reset_probability"].sum() == 0
    band = make_env(layout, num_envs=8, seed=1, reset={"mode": "band", "band": (1.0, 2.0)})
    d = band.reset()["geodesic_distance"].reshape(-1)
    # starts are cells of the band, moved off walls by up to a quarter cell: within one cell of the band
    assert ((d >= 0.5) & (d <= 2.5)).all() and ((d >= 1.0) & (d <= 2.0)).float().mean() > 0.5
    with pytest.raises(ValueError, match="reset mode"):
        ResetDistribution("teleport")
    with pytest.raises(ValueError, match="no free cell"):
        make_env(layout, reset={"mode": "band", "band": (90.0, 99.0)}).reset()


def _starts_off_the_fixed_start(td, layout) -> list[bool]:
    start = torch.tensor(layout.start_xy, dtype=torch.float64)
    return ((td["gps"] - start).norm(dim=-1) > 0.05).tolist()


def test_reset_probability_given_at_reset_is_per_sub_env():
    layout = ge.Layout.builtin("simple")
    env = make_env(layout, num_envs=4, seed=0, reset={"mode": "route", "probability": 0.5})
    probability = torch.tensor([[1.0], [0.0], [1.0], [0.0]])
    td = env.reset(TensorDict(reset_probability=probability, batch_size=[4]))
    assert torch.equal(td["reset_probability"], probability)
    assert _starts_off_the_fixed_start(td, layout) == [True, False, True, False]
    # a partial reset with a value: only the reset sub-envs take it; the others keep theirs
    td = env.reset(TensorDict(reset_probability=torch.ones(4, 1), _reset=torch.tensor([[False], [True], [False],
                                                                                        [False]]), batch_size=[4]))
    assert td["reset_probability"][1].item() == 1.0
    assert env.sim.start_probability.tolist() == [1.0, 1.0, 1.0, 0.0]  # in force: sub-env 3 was not reset
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        env.reset(TensorDict(reset_probability=torch.full((4, 1), 1.5), batch_size=[4]))
    fixed = make_env(layout, num_envs=2, seed=0)  # mode "start": no curriculum, whatever the input says
    td = fixed.reset(TensorDict(reset_probability=torch.ones(2, 1), batch_size=[2]))
    assert td["reset_probability"].sum() == 0 and _starts_off_the_fixed_start(td, layout) == [False, False]


def test_reset_probability_written_by_the_policy_reaches_auto_resets():
    """What a curriculum does in a collector (worker processes too): a policy module writes the probability
    every step, TorchRL carries it to the step, and the env uses it at the next (auto-)reset of each sub-env."""
    layout = ge.Layout.builtin("simple")
    env = make_env(layout, num_envs=4, seed=1, time_limit=3, reset={"mode": "route", "probability": 0.5})
    wanted = torch.tensor([[0.0], [1.0], [0.0], [1.0]])
    writes = TensorDictModule(lambda obs: (torch.full(obs.shape[:1], int(Macro.WAIT)), wanted.clone()),
                              in_keys=["gps"], out_keys=["action", "reset_probability"])
    data = env.rollout(9, writes, break_when_any_done=False)  # three episodes per sub-env, two auto-resets
    after_reset = data[:, 3]  # the first step of the second episode: its reset output is the root of this step
    assert torch.equal(data["reset_probability"][:, 0], wanted)  # the policy's, carried into the step
    assert env.sim.start_probability.tolist() == wanted.reshape(-1).tolist()
    assert _starts_off_the_fixed_start(after_reset, layout) == [False, True, False, True]


def test_reset_probability_equal_to_the_default_draws_the_same_starts():
    layout = ge.Layout.builtin("simple")

    def starts(given: bool):
        env = make_env(layout, num_envs=6, seed=3, reset={"mode": "band", "probability": 0.25})
        td = TensorDict(reset_probability=torch.full((6, 1), 0.25), batch_size=[6]) if given else None
        return env.reset(td)["gps"]

    a, b = starts(False), starts(True)
    assert torch.equal(a, b) and any(_starts_off_the_fixed_start(TensorDict(gps=a, batch_size=[6]), layout))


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
        return TransformedEnv(env, FlatObservation()).rollout(8, break_when_any_done=False)["next", "observation"]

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
    for env_id in ("GuideDog/Simple-v0", "GuideDog/Dynamic-v0"):
        env = gym.make(env_id)
        check_env(env.unwrapped, skip_render_check=True)
        assert env.action_space == gym.spaces.Discrete(BASIC_MACROS)
    env = gym.make("GuideDog/Simple-v0")
    obs, info = env.reset(seed=0)
    obs2, _ = env.reset(seed=0)
    assert np.array_equal(obs, obs2) and obs.shape == env.observation_space.shape
    obs, reward, terminated, truncated, info = env.step(int(Macro.FORWARD))
    assert set(info["events"]) == {"collision", "fell", "reached_goal", "timed_out", "diverged"}
    with pytest.raises(ValueError, match="Discrete"):
        env.unwrapped.step(5)
    no_gps = gym.make("GuideDog/Simple-v0", observation_keys=("heading", "goal_vector", "lidar"))
    obs, _ = no_gps.reset(seed=0)
    assert obs.shape == no_gps.observation_space.shape == (2 + 2 + 36,)


def test_episode_statistics_remember_the_start_distance_for_spl():
    layout = ge.Layout.builtin("simple")
    env = TransformedEnv(make_env(layout, num_envs=4, seed=0, reset={"mode": "route"}), ge.EpisodeStatistics())
    td = env.reset()
    start = td["geodesic_distance"].clone()
    assert (start < layout.shortest_path_length() - 0.5).any()  # curriculum starts nearer the goal
    td = env.rand_step(td)
    assert torch.equal(td["next", "episode", "start_distance"], start.to(torch.float32))  # SPL's denominator


def test_gymnasium_render_shows_the_arena():
    env = gym.make("GuideDog/Simple-v0", render_mode="rgb_array", render_size=96)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (96, 96, 3)
    assert (frame.max(axis=-1) < 20).mean() < 0.05  # the top-down camera sees floor and walls, no black void
    env.close()
