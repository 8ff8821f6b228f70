"""Pedestrians that give way: "stop" (the default) exactly as recorded before "sidestep" existed; "sidestep" steps
to the free side, slows, waits when it cannot pass, returns to its loop, never walks into a wall or an agent;
the option's path through load / make_env; small versions of benchmarks/pedestrians.py."""

import numpy as np
import pytest
from scripts import ROOT, load_benchmark  # tests/scripts.py

import guidedog.envs as ge
from guidedog.envs import Layout, ResetDistribution
from guidedog.envs.pedestrians import (
    AGENT_RADIUS,
    PEDESTRIAN_RADIUS,
    WALL_MARGIN,
    CrowdConfig,
    PedestrianRoutes,
)
from guidedog.envs.simulator import BatchedSimulator

# Recorded from the code before pedestrian_avoidance existed (commit 7c2e816's controller) by the procedures
# below: the controller on seeded inputs, load("dynamic") and the batched simulator driven by the route follower.
REFERENCE = ROOT / "tests" / "data" / "pedestrians_stop_reference.npz"
SIDESTEP = CrowdConfig(pedestrian_avoidance="sidestep")



bench = load_benchmark("pedestrians")


# ---------------------------------------------------------------------------------------------- "stop": as before
def test_stop_commands_are_bit_identical_to_the_recorded_controller():
    ref = np.load(REFERENCE)
    routes = PedestrianRoutes(Layout.builtin("dynamic"))
    pos, tgt, spd, robot = (ref[k] for k in ("ctrl_positions", "ctrl_targets", "ctrl_speeds", "ctrl_robot"))
    for yd in (0.0, 1.0):
        calls = [
            routes.commands(pos, tgt, spd, 0.3, robot, yd),  # the simulator's call
            routes.commands(pos, tgt, spd, 0.3, robot, crowd=CrowdConfig(yield_distance=yd)),  # the task's
            routes.commands(pos, tgt, spd, 0.3, agents=robot[:, None], crowd=CrowdConfig(yield_distance=yd)),
        ]
        for vel, nxt in calls:
            assert np.array_equal(vel, ref[f"ctrl_velocity_{yd:g}"]) and np.array_equal(nxt, ref[f"ctrl_next_{yd:g}"])
    vel, nxt = routes.commands(pos, tgt, spd, 0.3)
    assert np.array_equal(vel, ref["ctrl_velocity_none"]) and np.array_equal(nxt, ref["ctrl_next_none"])
    assert not np.array_equal(ref["ctrl_velocity_0"], ref["ctrl_velocity_1"])  # the inputs do make some yield


def _follow(seed, steps, **options):
    env = ge.load("dynamic", seed=seed, **options)
    follower = ge.RouteFollower(env.task.layout)
    ts = env.reset()
    idx = env.task._index
    peds, gps = [], []
    for _ in range(steps):
        obs = ts.observation
        ts = env.step(follower(obs["gps"][None], np.array([np.arctan2(obs["heading"][1], obs["heading"][0])]))[0])
        peds.append(env.physics.data.ptr.qpos[idx.ped_qpos].copy())
        gps.append(ts.observation["gps"].copy())
        if ts.last():
            break
    return np.array(peds), np.array(gps)


def test_stop_worlds_are_bit_identical_to_the_recorded_trajectories():
    ref = np.load(REFERENCE)
    for seed in (0, 3):  # load(): the default mode, and "stop" named
        for options in ({}, {"pedestrian_avoidance": "stop"}):
            peds, gps = _follow(seed, 150, **options)
            assert np.array_equal(peds, ref[f"load_peds_{seed}"]) and np.array_equal(gps, ref[f"load_gps_{seed}"])
    sim = BatchedSimulator("dynamic", num_envs=4, seed=11, reset=ResetDistribution("route", probability=1.0))
    obs = sim.reset()
    follower = ge.RouteFollower(sim.layout)
    peds = []
    for _ in range(100):
        obs = sim.step(follower(obs["gps"], np.arctan2(obs["heading"][:, 1], obs["heading"][:, 0])))
        done = (obs["terminated"] | obs["truncated"]).reshape(-1)
        if done.any():
            obs = sim.reset(np.flatnonzero(done))
        peds.append(sim.pedestrian_positions)
    assert np.array_equal(np.array(peds), ref["batched_peds"])


# ---------------------------------------------------------------------------------------------- the option
def test_the_option_defaults_to_stop_and_flows_through_load_and_make_env():
    assert CrowdConfig().pedestrian_avoidance == "stop" and CrowdConfig().avoidance_distance == 2.0
    assert ge.load("dynamic").task._crowd == CrowdConfig()
    env = ge.load("dynamic", pedestrian_avoidance="sidestep", avoidance_distance=1.5)
    assert env.task._crowd == CrowdConfig(pedestrian_avoidance="sidestep", avoidance_distance=1.5)
    benv = ge.make_env("dynamic", num_envs=2, seed=0, pedestrian_avoidance="sidestep")
    assert benv.sim.crowd.pedestrian_avoidance == "sidestep"
    with pytest.raises(ValueError, match="pedestrian_avoidance must be one of"):
        ge.load("dynamic", pedestrian_avoidance="dodge")
    with pytest.raises(ValueError, match="avoidance_distance"):
        ge.load("dynamic", avoidance_distance=-1.0)
    with pytest.raises(TypeError, match="pedestrian_avoidance"):  # listed among the known options
        ge.load("dynamic", avoidance="sidestep")
    routes = PedestrianRoutes(Layout.builtin("dynamic"))
    pos, tgt, spd = routes.sample(np.random.RandomState(0))
    with pytest.raises(ValueError, match="not both"):
        routes.commands(pos, tgt, spd, 0.3, pos[:, 0], 1.0, crowd=SIDESTEP)


def test_the_batched_world_sidesteps_like_load_step_for_step():
    env = ge.load("dynamic", seed=5, pedestrian_avoidance="sidestep")
    sim = BatchedSimulator("dynamic", num_envs=1, seed=5, pedestrian_avoidance="sidestep")
    env.reset()
    sim.reset()
    follower = ge.RouteFollower(sim.layout)
    for _ in range(60):
        obs = sim.observation()
        a = follower(obs["gps"], np.arctan2(obs["heading"][:, 1], obs["heading"][:, 0]))
        env.step(a[0])
        sim.step(a)
        assert np.array_equal(env.physics.data.ptr.qpos[env.task._index.ped_qpos], sim.pedestrian_positions[0])


# ---------------------------------------------------------------------------------------------- the controller
CORRIDOR = bench.CORRIDOR  # 1 m corridor along x, walls at y = -0.5 and 0.5


def _corridor_command(ped_xy, robot_xy, target_x=-3.75, speed=1.0, crowd=SIDESTEP, **kwargs):
    """One pedestrian of the corridor walking towards ``target_x`` along its lane; its command (2,)."""
    routes = PedestrianRoutes(CORRIDOR)
    target = int(np.argmin(np.abs(routes.waypoints[0, :, 0] - target_x)))
    robot = None if robot_xy is None else np.array([robot_xy], float)
    vel, _ = routes.commands(np.array([[ped_xy]], float), np.array([[target]]), np.array([[speed]]), 0.3, robot,
                             crowd=crowd, **kwargs)
    return vel[0, 0]


def test_sidestep_shifts_to_the_free_side_and_slows():
    # walking -x in the lower lane (y = -0.25): its right is +y. The robot dead ahead in the same lane: the
    # lower wall rules out its left, so it steps right, towards the free upper lane, and slows down
    v = _corridor_command((1.0, -0.25), (-0.5, -0.25))
    assert v[1] > 0.3 and -0.6 < v[0] < 0
    # the robot ahead in the upper lane: no room needed beyond the lane it walks (it keeps to the lower wall)
    v = _corridor_command((1.0, -0.25), (-0.5, 0.25))
    assert abs(v[1]) < 0.05 and v[0] < 0
    # in the upper lane with the robot ahead in it: steps to its left, down into the lower lane
    routes = PedestrianRoutes(Layout.from_text(CORRIDOR.to_text().replace("2,17 2,2", "1,17 1,2"), shape=(4, 20)))
    vel, _ = routes.commands(np.array([[[1.0, 0.25]]]), np.array([[1]]), np.array([[1.0]]), 0.3,
                             np.array([[-0.5, 0.25]]), crowd=SIDESTEP)
    assert vel[0, 0, 1] < -0.3
    # open floor, the robot dead ahead: a tie, broken to the pedestrian's right
    rows = ["#" * 12, "#S" + "." * 9 + "#", *["#" + "." * 10 + "#"] * 8, "#" + "." * 9 + "G#", "#" * 12]
    routes = PedestrianRoutes(Layout.from_text("\n".join(rows) + "\npedestrian 1.0: 5,9 5,2\n", shape=(12, 12)))
    start = routes.waypoints[0, 0]
    vel, _ = routes.commands(start[None, None] - [[[0.5, 0]]], np.array([[1]]), np.array([[1.0]]), 0.3,
                             start[None] - [[2.0, 0]], crowd=SIDESTEP)
    assert vel[0, 0, 1] > 0.3  # walking -x its right is +y


def test_sidestep_waits_when_it_cannot_pass_and_walks_on_once_past():
    # a robot standing in the middle of the 1 m corridor blocks it: the pedestrian squeezes aside and waits
    v = _corridor_command((0.6, -0.25), (0.0, 0.0))
    assert abs(v[0]) < 1e-9
    # the same robot 2.5 m away (beyond avoidance_distance): walks on at full speed, as "stop" does
    assert np.allclose(_corridor_command((2.5, -0.25), (0.0, 0.0)), [-1.0, 0.0])
    # past the robot (behind by more than a body gap), off its lane: walks on, back towards its line
    v = _corridor_command((-1.0, 0.25), (0.0, -0.2))
    assert v[0] < -0.9 and v[1] < -0.3
    # an agent behind a wall is not seen: no sidestep for a robot beyond the corridor's wall
    v = _corridor_command((1.0, -0.25), (-0.2, -1.25))
    assert np.allclose(v, [-1.0, 0.0])


def test_sidestep_without_agents_in_range_walks_like_stop():
    routes = PedestrianRoutes(Layout.builtin("dynamic"))
    pos, tgt, spd = routes.sample(np.random.RandomState(1), batch=32)  # on their loops
    far = np.full((32, 2), 20.0)
    stop, stop_next = routes.commands(pos, tgt, spd, 0.3, far, 1.0)
    side, side_next = routes.commands(pos, tgt, spd, 0.3, far, crowd=SIDESTEP)
    assert np.array_equal(stop, side) and np.array_equal(stop_next, side_next)
    assert np.array_equal(routes.commands(pos, tgt, spd, 0.3, crowd=SIDESTEP)[0], stop)


def _random_states(routes, rng, batch, off_line=0.3, agents=1):
    pos, tgt, spd = routes.sample(rng, batch)
    pos = pos + rng.uniform(-off_line, off_line, size=pos.shape)
    # keep pedestrians where their bodies fit (as physics does)
    clear = routes.wall_clearance(pos) >= PEDESTRIAN_RADIUS
    pos = np.where(clear[..., None], pos, routes.sample(rng, batch)[0])
    near = pos[np.arange(batch)[:, None], rng.randint(routes.count, size=(batch, agents))]
    others = near + rng.uniform(-1.5, 1.5, size=near.shape)
    inside = routes.wall_clearance(others) < 0.16  # a robot's body keeps its centre this far off the walls
    return pos, tgt, spd, np.where(inside[..., None], 100.0, others)


def test_sidestep_never_walks_into_a_wall_or_through_an_agent():
    layout = Layout.builtin("dynamic")
    routes = PedestrianRoutes(layout)
    rng = np.random.RandomState(0)
    pos, tgt, spd, others = _random_states(routes, rng, batch=400, agents=2)
    horizon = 0.3
    vel, _ = routes.commands(pos, tgt, spd, horizon, agents=others, crowd=SIDESTEP)
    moved = np.abs(vel - routes.commands(pos, tgt, spd, horizon)[0]).max(axis=-1) > 1e-12
    assert moved.mean() > 0.2  # many of them give way
    # the controller checks 6 points of the straight walk; between them it may come up to a mm closer
    needed = np.minimum(PEDESTRIAN_RADIUS + WALL_MARGIN, routes.wall_clearance(pos)) - 1e-3
    for t in np.linspace(0.0, 1.0, 21):  # the straight walk this macro
        assert np.all(routes.wall_clearance(pos + t * vel * horizon)[moved] >= needed[moved])
    # an agent it does not touch now, it does not touch at the end of the macro if the agent stands still
    reach = PEDESTRIAN_RADIUS + AGENT_RADIUS
    before = np.linalg.norm(others[:, None] - pos[:, :, None], axis=-1)
    after = np.linalg.norm(others[:, None] - (pos + vel * horizon)[:, :, None], axis=-1)
    assert np.all(after[before >= reach] >= reach - 1e-9)


def test_sidestep_is_vectorised_over_worlds_and_takes_agents_and_per_world_walls():
    layout = Layout.builtin("dynamic")
    routes = PedestrianRoutes(layout)
    pos, tgt, spd, others = _random_states(routes, np.random.RandomState(2), batch=24, agents=2)
    vel, nxt = routes.commands(pos, tgt, spd, 0.3, others[:, 0], agents=others[:, 1:], crowd=SIDESTEP)
    for i in range(24):  # one world at a time gives the same commands
        v, n = routes.commands(pos[i:i + 1], tgt[i:i + 1], spd[i:i + 1], 0.3, agents=others[i:i + 1], crowd=SIDESTEP)
        assert np.array_equal(v, vel[i:i + 1]) and np.array_equal(n, nxt[i:i + 1])
    walls = np.broadcast_to(layout.walls, (24, *layout.walls.shape))
    v, _ = routes.commands(pos, tgt, spd, 0.3, agents=others, crowd=SIDESTEP, walls=walls)
    assert np.array_equal(v, vel)
    # a handler (a second agent) is given way to like the robot; a world with a wall where the free side was
    # makes the pedestrian step the other way
    v = _corridor_command((1.0, -0.25), None, agents=np.array([[[-0.5, -0.25]]]))
    assert v[1] > 0.3
    walls = CORRIDOR.walls.copy()
    walls[1, 1:19] = True  # the upper lane walled up: no free side, it waits short of the handler instead
    v = _corridor_command((0.15, -0.25), None, agents=np.array([[[-0.5, -0.25]]]), walls=walls[None])
    assert abs(v[1]) < 1e-9 and abs(v[0]) < 1e-9


def test_wall_clearance_is_the_distance_to_the_nearest_wall_cell():
    layout = Layout.builtin("dynamic")
    routes = PedestrianRoutes(layout)
    rng = np.random.RandomState(3)
    xy = rng.uniform(-5, 5, size=(500, 2))
    cells = np.argwhere(layout.walls)
    lo = layout.cell_to_world(cells) + [-0.25, -0.25]  # each wall cell's box (x0, y0) .. (x0 + 0.5, y0 + 0.5)
    dx = np.maximum(np.maximum(lo[None, :, 0] - xy[:, None, 0], xy[:, None, 0] - lo[None, :, 0] - 0.5), 0)
    dy = np.maximum(np.maximum(lo[None, :, 1] - xy[:, None, 1], xy[:, None, 1] - lo[None, :, 1] - 0.5), 0)
    brute = np.minimum(np.hypot(dx, dy).min(axis=1), layout.cell_size)
    assert np.allclose(routes.wall_clearance(xy), brute)


# ---------------------------------------------------------------------------------------------- the corridor
def test_in_a_1m_corridor_a_sidestepping_pedestrian_leaves_half_a_metre_and_the_follower_passes():
    for seed in range(2):  # a robot standing in its lane
        run = bench.corridor_episode(seed, "sidestep", stand=True)
        assert run["free_width"] >= 0.5 and run["collisions"] == 0, run
    for seed in range(5):  # a robot walking its lane towards the goal
        run = bench.corridor_episode(seed, "sidestep")
        assert run["passed"] and run["free_width"] >= 0.5, run


def test_in_a_1m_corridor_a_stopping_pedestrian_blocks_the_follower():
    for seed in range(2):
        run = bench.corridor_episode(seed, "stop")
        assert not run["passed"] and run["collisions"] > 0 and run["free_width"] < 0.1, run


def test_sidestep_worlds_are_deterministic():
    a = _follow(3, 40, pedestrian_avoidance="sidestep")
    b = _follow(3, 40, pedestrian_avoidance="sidestep")
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], _follow(3, 40)[0])  # and it does change what pedestrians do
