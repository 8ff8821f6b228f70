"""The dm_control task: LiDAR, collision, fall, goal, time-out, pedestrians, seeding, options; the torch-free
world."""

import subprocess
import sys
from pathlib import Path

import dm_env
import numpy as np
import pytest

import guidedog.envs as ge
from guidedog.envs import BASIC_MACROS, EVENT_KEYS, Layout, Macro

CORRIDOR = """
##########
#S.......#
#........#
#.......G#
##########
"""

# a pedestrian whose loop runs through the wall at column 5: walls must stop it
BLOCKED = """
##########
#S...#...#
#....#...#
#....#..G#
#........#
##########
pedestrian 1.0: 2,2 2,7
"""


def corridor_env(text=CORRIDOR, shape=(5, 10), **options):
    return ge.load(Layout.from_text(text, shape=shape), seed=0, **options)


def heading(obs):
    return float(np.arctan2(obs["heading"][1], obs["heading"][0]))


def test_specs_and_observation_keys():
    env = corridor_env()
    spec = env.action_spec()
    assert isinstance(spec, dm_env.specs.DiscreteArray) and spec.num_values == BASIC_MACROS == 4
    ts = env.reset()
    obs = ts.observation
    for key in ("lidar", "gps", "heading", "gyro", "accelerometer", "upright", "velocity", "goal_vector", "touch",
                *EVENT_KEYS):
        assert key in obs and np.all(np.isfinite(obs[key])), key
    assert EVENT_KEYS == ("collision", "fell", "reached_goal", "timed_out", "diverged") and "timeout" not in obs
    assert obs["lidar"].shape == (36,)
    assert "egocentric_camera" not in obs  # off by default
    assert obs["upright"][0] > 0.95
    assert np.allclose(obs["gps"], env.task.layout.start_xy, atol=0.05)
    assert obs["touch"].sum() > 0  # standing on its feet after the settle
    # the goal lies ahead and to the right (east, then one row down) in the robot's frame
    assert obs["goal_vector"][0] > 3.0 and obs["goal_vector"][1] < 0


def test_lidar_reads_known_wall_distance():
    env = corridor_env()
    ts = env.reset()
    data = env.physics.data.ptr
    idx = env.task._index
    torso = data.xpos[idx.torso_body]
    yaw = heading(ts.observation)
    east_wall_face = 2.5 - 0.5  # the map is 5 m wide (x in [-2.5, 2.5]); the last column is wall
    west_wall_face = -2.5 + 0.5
    lidar = ts.observation["lidar"]
    n = len(lidar)
    assert abs(yaw) < 0.05
    assert lidar[0] == pytest.approx((east_wall_face - torso[0]) / np.cos(yaw), abs=0.02)
    assert lidar[n // 2] == pytest.approx((torso[0] - west_wall_face) / np.cos(yaw), abs=0.02)
    north_wall_face = 2.5 * 0.5 - 0.5  # 5 rows: y in [-1.25, 1.25]
    assert lidar[n // 4] == pytest.approx(north_wall_face - torso[1], abs=0.02)
    assert lidar.max() <= env.task.lidar_config.max_range
    # it never sees the robot itself: nothing is closer than the nearest wall (north, a quarter cell away)
    assert lidar.min() == pytest.approx(north_wall_face - torso[1], abs=0.02)


def test_lidar_range_cap_and_beam_count_option():
    env = corridor_env(num_beams=64, max_range=1.0)
    obs = env.reset().observation
    assert obs["lidar"].shape == (64,)
    assert obs["lidar"][0] == pytest.approx(1.0)  # the east wall is 3.5 m away: capped


def test_walking_into_a_wall_is_a_collision_and_does_not_flip():
    env = corridor_env()
    env.reset()
    # face the north wall from 0.35 m away
    env.task.place_robot(env.physics, env.task.layout.cell_to_world((2, 3)) + [0, 0.15], yaw=np.pi / 2, settle=True)
    collided = False
    for _ in range(20):
        ts = env.step(Macro.FORWARD)
        collided |= bool(ts.observation["collision"][0])
        assert not ts.observation["fell"][0]
    assert collided
    assert ts.observation["upright"][0] > 0.8


def test_free_walking_is_not_a_collision():
    env = corridor_env()
    env.reset()
    for _ in range(10):
        ts = env.step(Macro.FORWARD)
        assert ts.observation["collision"][0] == 0


def test_tipped_robot_falls_and_terminates():
    env = corridor_env()
    env.reset()
    on_its_side = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])  # 90 degrees about x
    env.task.place_robot(env.physics, env.task.layout.cell_to_world((2, 4)), quat=on_its_side)
    ts = env.step(Macro.WAIT)
    assert ts.observation["fell"][0] == 1
    assert ts.last() and ts.discount == 0.0
    scheme = env.task._reward_fn
    assert ts.reward == pytest.approx(-50 + scheme.step_near + (scheme.step_far - scheme.step_near) * 1.0, abs=10)


def test_robot_on_the_goal_terminates_with_goal_reward():
    env = corridor_env()
    env.reset()
    env.task.place_robot(env.physics, env.task.layout.goal_xy, yaw=0.0)
    ts = env.step(Macro.WAIT)
    assert ts.observation["reached_goal"][0] == 1
    assert ts.last() and ts.discount == 0.0
    assert ts.reward == pytest.approx(100 - 1, abs=0.5)  # goal bonus plus the near-goal step penalty


def test_time_limit_truncates():
    env = corridor_env(time_limit=3)
    env.reset()
    steps = [env.step(Macro.WAIT) for _ in range(3)]
    assert [s.last() for s in steps] == [False, False, True]
    assert steps[-1].observation["timed_out"][0] == 1 and steps[-1].discount == 1.0
    assert env.step(Macro.WAIT).first()  # dm_env restarts after LAST


def test_pedestrian_is_stopped_by_a_wall():
    env = ge.load(Layout.from_text(BLOCKED, shape=(6, 10)), seed=0)
    env.reset()
    idx = env.task._index
    wall_face = -2.5 + 5 * 0.5  # the wall column 5 spans x in [0, 0.5]
    xs = []
    for _ in range(20):
        env.step(Macro.WAIT)
        xs.append(env.physics.data.ptr.qpos[idx.ped_qpos[0, 0]])
    radius = 0.2
    assert max(xs) < wall_face - radius + 0.02
    assert max(xs) > wall_face - radius - 0.1  # it did walk up to the wall


def test_pedestrians_move_on_their_loops():
    env = ge.load("dynamic", seed=3)
    env.reset()
    idx = env.task._index
    before = env.physics.data.ptr.qpos[idx.ped_qpos].copy()
    for _ in range(5):
        env.step(Macro.WAIT)
    after = env.physics.data.ptr.qpos[idx.ped_qpos]
    moved = np.linalg.norm(after - before, axis=1)
    speeds = env.task._ped_speeds[0]
    assert np.all(moved > 0.3 * speeds * 1.5)  # 5 macros = 1.5 s at >= 0.5 m/s, allowing for turns at corners
    assert np.all(moved < speeds * 1.5 + 0.05)


def _trajectory(seed, actions):
    env = ge.load("dynamic", seed=seed)
    env.reset()
    idx = env.task._index
    out = []
    for a in actions:
        ts = env.step(a)
        out.append(np.concatenate([ts.observation["gps"], ts.observation["lidar"],
                                   env.physics.data.ptr.qpos[idx.ped_qpos].ravel()]))
    return np.array(out)


def test_same_seed_same_trajectory():
    actions = np.random.default_rng(0).integers(0, BASIC_MACROS, size=15)
    a, b = _trajectory(1, actions), _trajectory(1, actions)
    assert np.array_equal(a, b)
    c = _trajectory(2, actions)
    assert not np.allclose(a[:, -10:], c[:, -10:])  # other seed: other pedestrian speeds and phases


def test_unknown_option_and_bad_values_are_clear_errors():
    with pytest.raises(TypeError, match="unknown world option 'beams'"):
        ge.load("simple", beams=3)
    with pytest.raises(ValueError, match="num_beams"):
        ge.load("simple", num_beams=0)
    with pytest.raises(ValueError, match="time_limit"):
        ge.load("simple", time_limit=-1)
    # the thesis reward's weights are thesis_* world options: collision_reward & co. are the progress reward's keys
    with pytest.raises(TypeError, match="unknown world option 'collision_reward'"):
        ge.load("simple", collision_reward=-1.0)
    with pytest.raises(ValueError, match="thesis reward goal"):
        ge.load("simple", thesis_goal=float("nan"))
    assert ge.load("simple", thesis_collision=-7.0).task._reward_fn == ge.ThesisReward(collision=-7.0)
    env = corridor_env()
    env.reset()
    with pytest.raises(ValueError, match="macro index"):
        env.step(7)


def test_egocentric_camera_renders_headless():
    env = corridor_env(camera=True, camera_size=(24, 32))
    obs = env.reset().observation
    img = obs["egocentric_camera"]
    assert img.shape == (24, 32, 3) and img.dtype == np.uint8
    assert img.std() > 1  # not a blank frame


def test_route_follower_walks_the_simple_maze():
    env = ge.load("simple", seed=0)
    follower = ge.RouteFollower(env.task.layout)
    ts = env.reset()
    while not ts.last():
        ts = env.step(follower(ts.observation["gps"][None], np.array([heading(ts.observation)]))[0])
    assert ts.observation["reached_goal"][0] == 1


OPEN = """
##########
#S.......#
#........#
#........#
#.......G#
##########
pedestrian 1.0: 2,1 2,8
"""


@pytest.mark.parametrize("yield_distance, waits", [(1.0, True), (0.0, False)])
def test_pedestrian_yields_to_a_robot_in_its_way(yield_distance, waits):
    env = ge.load(Layout.from_text(OPEN, shape=(6, 10)), seed=0, yield_distance=yield_distance)
    env.reset()
    idx = env.task._index
    ped = env.physics.data.ptr.qpos[idx.ped_qpos[0]].copy()
    # stand 0.8 m ahead of the pedestrian along its loop (it walks along row 2, towards +x first or back)
    target = env.task._ped_targets[0, 0]
    heading = np.sign(env.task.world.routes.waypoints[0, target, 0] - ped[0]) or 1.0
    env.task.place_robot(env.physics, ped + [0.8 * heading, 0.0], yaw=0.0, settle=True)
    start = env.physics.data.ptr.qpos[idx.ped_qpos[0]].copy()
    env.step(Macro.WAIT)
    moved = np.linalg.norm(env.physics.data.ptr.qpos[idx.ped_qpos[0]] - start)
    assert (moved < 0.05) == waits


def test_the_world_imports_no_torch():
    """The dm_env / gymnasium world, its layouts and the flat packing load without torch (a fresh interpreter)."""
    code = ("import sys; import guidedog.envs.layout, guidedog.envs.task, guidedog.envs.gym, guidedog.envs.flat, "
            "guidedog.envs.simulator, guidedog.envs.oracle, guidedog.envs.draw; "
            "import guidedog.envs as ge; ge.load('simple').reset(); "
            "print(sorted(m for m in ('torch', 'tensordict', 'torchrl') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
