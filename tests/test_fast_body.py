"""The fast body: the same world with the walker swapped (issue 14, part 3)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import guidedog.envs as ge  # noqa: E402
from guidedog.envs import BASIC_MACROS, Layout, Macro  # noqa: E402
from guidedog.envs.bodies import make_body  # noqa: E402
from guidedog.envs.fast_body import FastMotion  # noqa: E402

KEYS = ("gps", "heading", "lidar", "gyro", "velocity", "accelerometer", "goal_vector", "touch", "upright",
        "collision", "reward", "geodesic_distance")

CORRIDOR = Layout.from_text("""
##########
#S.......#
#.......G#
##########
""", shape=(4, 10), name="short_corridor")


def test_n1_batched_matches_its_dm_control_task_step_for_step():
    sim = ge.BatchedSimulator("dynamic", num_envs=1, seed=5, body="fast")
    env = ge.load("dynamic", seed=5, body="fast")
    obs, ts = sim.reset(), env.reset()
    rng = np.random.default_rng(1)
    for _ in range(40):
        action = int(rng.integers(0, BASIC_MACROS))
        obs, ts = sim.step(np.array([action])), env.step(action)
        for key in ("gps", "heading", "lidar", "gyro", "velocity", "accelerometer", "goal_vector", "touch",
                    "collision"):
            np.testing.assert_array_equal(obs[key][0], ts.observation[key], err_msg=key)
        assert obs["reward"][0, 0] == ts.reward


def test_same_keys_shapes_and_dtypes_as_the_quadruped():
    fast = ge.BatchedSimulator("simple", num_envs=2, seed=0, body="fast").observation_shapes
    quad = ge.BatchedSimulator("simple", num_envs=2, seed=0).observation_shapes
    assert fast == quad


def test_a_macro_moves_exactly_the_models_mean_in_free_space():
    mean = np.zeros((4, 4, 3))
    mean[:, Macro.FORWARD] = (0.1, 0.02, 0.05)  # forward, lateral (left), yaw
    sim = ge.BatchedSimulator(CORRIDOR, num_envs=1, seed=0, body="fast")
    sim.body.motion = FastMotion(mean=mean, noise=False)
    obs = sim.reset()
    xy0, yaw0 = obs["gps"][0], np.arctan2(obs["heading"][0, 1], obs["heading"][0, 0])
    obs = sim.step(np.array([Macro.FORWARD]))
    d = obs["gps"][0] - xy0
    c, s = np.cos(yaw0), np.sin(yaw0)
    np.testing.assert_allclose([c * d[0] + s * d[1], -s * d[0] + c * d[1]], [0.1, 0.02], atol=1e-9)
    yaw1 = np.arctan2(obs["heading"][0, 1], obs["heading"][0, 0])
    np.testing.assert_allclose(yaw1 - yaw0, 0.05, atol=1e-9)
    assert not obs["collision"][0, 0] and obs["touch"][0].sum() == 0  # no feet: its touch sensors read 0


def test_the_fitted_model_conditions_on_the_previous_macro():
    motion = FastMotion()
    fwd_after_fwd = motion.mean[Macro.FORWARD, Macro.FORWARD, 0]
    fwd_after_wait = motion.mean[Macro.WAIT, Macro.FORWARD, 0]
    assert 0.07 < fwd_after_fwd < 0.1 and fwd_after_wait < 0.8 * fwd_after_fwd  # it accelerates out of a stand
    assert motion.mean[Macro.WAIT, Macro.TURN_LEFT, 2] > 0 > motion.mean[Macro.WAIT, Macro.TURN_RIGHT, 2]


def test_walls_stop_it_with_a_real_contact():
    sim = ge.BatchedSimulator(CORRIDOR, num_envs=1, seed=0, body="fast")
    obs = sim.reset()
    sim.place_robot([0], (1.5, -0.25), 0.0)  # facing the east wall at x = 2.0 (cells of 0.5 m)
    collided = False
    for _ in range(20):
        obs = sim.step(np.array([Macro.FORWARD]))
        collided |= bool(obs["collision"][0, 0])
        assert sim.touched["walls"][0] == obs["collision"][0, 0] and not sim.touched["crowd"][0]  # says what
    assert collided
    assert obs["gps"][0, 0] < 2.0 - 0.15 + 0.03  # its front face stops at the wall (contacts are soft at 75 ms)
    sim.reset()
    assert not any(hit[0] for hit in sim.touched.values())


def test_touched_tells_a_pedestrian_from_a_wall():
    sim = ge.BatchedSimulator("dynamic", num_envs=2, seed=0, body="fast")
    sim.reset()
    ped = sim.pedestrian_positions[0, 0]
    sim.place_robot([0], (ped[0] + 0.25, ped[1]), 0.0)  # sub-env 0's dog inside a pedestrian's reach
    obs = sim.step(np.array([Macro.WAIT, Macro.WAIT]))
    assert obs["collision"][:, 0].tolist() == [True, False]
    assert sim.touched["crowd"].tolist() == [True, False] and not sim.touched["walls"].any()


def test_noise_is_seeded_and_per_sub_env():
    def run(seed):
        sim = ge.BatchedSimulator("simple", num_envs=2, seed=seed, body="fast")
        sim.reset()
        for _ in range(5):
            obs = sim.step(np.array([Macro.FORWARD, Macro.FORWARD]))
        return obs["gps"]

    a, b, c = run(0), run(0), run(1)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[0], a[1])  # each sub-env draws its own noise
    assert not np.array_equal(a, c)


def test_state_restores_exactly_mid_episode():
    sim = ge.BatchedSimulator("dynamic", num_envs=3, seed=2, body="fast")
    sim.reset()
    rng = np.random.default_rng(0)
    for _ in range(7):
        sim.step(rng.integers(0, 4, size=3))
    state = sim.get_state()
    actions = rng.integers(0, 4, size=(10, 3))
    first = [sim.step(a)["lidar"].copy() for a in actions]
    other = ge.BatchedSimulator("dynamic", num_envs=3, seed=99, body="fast")
    other.reset()
    other.set_state(state)
    second = [other.step(a)["lidar"].copy() for a in actions]
    np.testing.assert_array_equal(np.stack(first), np.stack(second))


def test_unknown_body_is_a_one_line_error():
    with pytest.raises(ValueError, match="unknown body 'quadrupod'; known bodies: quadruped, fast"):
        make_body("quadrupod", ge.GaitConfig())
    with pytest.raises(ValueError, match="unknown body"):
        ge.load("simple", body="cheetah")
    with pytest.raises(ValueError, match="shape"):
        FastMotion(mean=np.zeros((4, 3)))


def test_gym_and_torchrl_take_the_body():
    env = gym.make("GuideDog/Simple-v0", body="fast")
    obs, _ = env.reset(seed=0)
    assert env.unwrapped.sim.body.name == "fast" and obs.shape == env.observation_space.shape
    env.close()
    from torchrl.envs.utils import check_env_specs

    tenv = ge.make_env("simple", num_envs=2, seed=0, body="fast")
    check_env_specs(tenv)
    assert tenv.sim.body.name == "fast"


def test_a_macro_that_starts_in_contact_uses_the_contact_tables():
    free = np.zeros((4, 4, 3))
    free[:, Macro.FORWARD, 0] = 0.1
    touching = np.zeros((4, 4, 3))
    touching[:, Macro.FORWARD, 2] = 0.2  # in contact, FORWARD only turns the body: a made-up table, easy to see
    motion = FastMotion(mean=free, std=np.zeros((4, 4, 3)), contact_mean=touching, contact_std=np.zeros((4, 4, 3)),
                        noise=False)
    move = motion.displacement(np.array([0, 0]), np.array([0, 0]), np.zeros((2, 3)), np.array([False, True]))
    np.testing.assert_array_equal(move, [[0.1, 0, 0], [0, 0, 0.2]])
    sim = ge.BatchedSimulator(CORRIDOR, num_envs=1, seed=0, body="fast")
    sim.body.motion = motion
    sim.reset()
    sim.place_robot([0], (1.8, -0.25), 0.0)  # its front 5 cm from the east wall: the next macro touches it
    obs = sim.step(np.array([Macro.FORWARD]))
    assert obs["collision"][0, 0]
    yaw0, x0 = np.arctan2(obs["heading"][0, 1], obs["heading"][0, 0]), obs["gps"][0, 0]
    obs = sim.step(np.array([Macro.FORWARD]))
    yaw1 = np.arctan2(obs["heading"][0, 1], obs["heading"][0, 0])
    assert 0.1 < yaw1 - yaw0 <= 0.2 + 1e-9  # it turns (its corner against the wall holds it back a little) ...
    assert obs["gps"][0, 0] < x0 + 0.005  # ... and does not walk on (its corner pushes it back off the wall)
    with pytest.raises(ValueError, match="both contact_mean and contact_std"):
        FastMotion(contact_std=None)
