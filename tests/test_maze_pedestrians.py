"""A different maze with its own pedestrians in every sub-env of one batch (issue 14, part 2): a pool of
pedestrian bodies, per-world routes, the unused bodies parked; the gymnasium adapter, make_env and load()."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

import guidedog.envs as ge
from guidedog.envs import BASIC_MACROS, GuideDogGymEnv, Macro, ResetDistribution, make_env, mazes
from guidedog.envs.pedestrians import parking_spots
from guidedog.envs.simulator import BatchedSimulator

TOL = dict(rtol=0, atol=1e-6)  # a one-maze world has merged wall boxes: ray and contact maths round differently


@pytest.fixture(scope="module")
def four():
    """Four mazes with 2, 0, 3 and 1 pedestrians."""
    return [mazes.generate(s, pedestrians=k) for s, k in ((1, 2), (2, 0), (3, 3), (4, 1))]


def on_their_mazes(layouts, **kw):
    """A batch whose sub-env i runs layouts[i] from its first episode (set_maze: no maze draw from its stream)."""
    sim = BatchedSimulator(layouts=layouts, num_envs=len(layouts), **kw)
    for i, maze in enumerate(layouts):
        sim.set_maze(i, maze)
    return sim


def step_all(sims, actions):
    return [sim.step(actions[i : i + 1]) for i, sim in enumerate(sims)]


def face_a_pedestrian(sim, i, waypoints, num_waypoints):
    """Stand sub-env i's robot on a waypoint of pedestrian 0's loop at least 1 m ahead of it, facing it."""
    ped = sim.pedestrian_positions[i, 0]
    target = sim.ped_targets[i, 0]
    for k in range(num_waypoints):
        w = waypoints[(target + k) % num_waypoints]
        if np.linalg.norm(w - ped) >= 1.0:
            break
    sim.place_robot([i], w, float(np.arctan2(*(ped - w)[::-1])))


@pytest.mark.parametrize("body,avoidance", [("quadruped", "stop"), ("quadruped", "sidestep"), ("fast", "stop"),
                                            ("fast", "sidestep")])
def test_each_sub_env_runs_as_a_one_maze_world_of_its_maze(four, body, avoidance):
    """Sub-env i of a batch of four mazes (2, 0, 3, 1 pedestrians; a pool of 3 bodies) against one-maze worlds of
    maze i drawing the same streams (RandomState(seed + i)): bit for bit against a pool world of that maze alone
    (``layouts=[maze]``, pools of the same sizes); against one compiled with the maze's own wall boxes
    (``BatchedSimulator(maze)``) to rounding, collisions included: the pool places the same merged boxes."""
    seed, kw = 10, dict(body=body, pedestrian_avoidance=avoidance)
    pool = on_their_mazes(four, seed=seed, **kw)
    assert pool.max_pedestrians == 3
    merged = [BatchedSimulator(m, num_envs=1, seed=seed + i, **kw) for i, m in enumerate(four)]
    alone = [on_their_mazes([m], seed=seed + i, max_pedestrians=3, max_wall_boxes=pool.mazes.max_wall_boxes, **kw)
             for i, m in enumerate(four)]
    pool.reset()
    for i in range(4):
        p = len(four[i].pedestrians)
        for single in (merged[i], alone[i]):
            single.reset()
            assert np.array_equal(pool.pedestrian_positions[i, :p], single.pedestrian_positions[0, :p])
        assert pool.pedestrian_active[i].tolist() == [True] * p + [False] * (3 - p)
        if p:  # the robot walks into a pedestrian's way: giving way, collisions
            routes = merged[i].routes
            for sim, k in ((merged[i], 0), (alone[i], 0), (pool, i)):
                face_a_pedestrian(sim, k, routes.waypoints[0], routes.num_waypoints[0])
    rng = np.random.default_rng(0)
    collisions = 0
    for t in range(30):
        actions = rng.choice([int(Macro.FORWARD)] * 3 + [int(Macro.WAIT), int(Macro.TURN_LEFT)], size=4)
        obs = pool.step(actions)
        for i, (one, same) in enumerate(zip(step_all(merged, actions), step_all(alone, actions))):
            p = len(four[i].pedestrians)
            assert all(np.array_equal(obs[k][i], same[k][0]) for k in obs), (t, i)
            assert np.array_equal(pool.pedestrian_positions[i, :p], alone[i].pedestrian_positions[0, :p])
            assert np.array_equal(obs["collision"][i], one["collision"][0]), (t, i)
            for key in ("lidar", "gps", "heading", "goal_vector", "geodesic_distance"):
                np.testing.assert_allclose(obs[key][i], one[key][0], **TOL, err_msg=f"{key} t={t} i={i}")
            np.testing.assert_allclose(pool.pedestrian_positions[i, :p], merged[i].pedestrian_positions[0], **TOL)
            collisions += int(one["collision"][0, 0])
    assert collisions > 0  # the comparison covered contacts with walls or people
    parked = ~pool.pedestrian_active
    assert np.array_equal(pool.pedestrian_positions[parked], np.broadcast_to(parking_spots(four[0], 3),
                                                                             (4, 3, 2))[parked])


def test_parked_pedestrians_are_invisible_to_the_lidar_and_never_collide(four):
    kw = dict(seed=0, body="fast")
    moved, still = on_their_mazes([four[3], four[2]], **kw), on_their_mazes([four[3], four[2]], **kw)
    obs = moved.reset()
    still.reset()
    assert moved.pedestrian_active.tolist() == [[True, False, False], [True, True, True]]
    xy, heading = obs["gps"], obs["heading"]
    # a parked body of sub-env 0 and a walking one of sub-env 1 put 0.45 m ahead of their robots
    for i, slot in ((0, 1), (1, 1)):
        moved._qpos[i, moved.index.ped_qpos[slot]] = xy[i] + 0.45 * heading[i]
        moved._qvel[i, moved.index.ped_qvel[slot]] = 0.0
    first = moved._cast_lidar(np.arange(2), moved._xpos[:, moved.index.torso_body], np.arctan2(*heading.T[::-1]))
    assert np.array_equal(first[0], obs["lidar"][0]) and not np.array_equal(first[1], obs["lidar"][1])
    for _ in range(4):
        a, b = moved.step(np.full(2, int(Macro.FORWARD))), still.step(np.full(2, int(Macro.FORWARD)))
        for key in a:
            assert np.array_equal(a[key][0], b[key][0]), key  # sub-env 0 as if the body were not there
    assert np.array_equal(moved.pedestrian_positions[0, 1], xy[0] + 0.45 * heading[0])  # never pushed, never moves


def test_a_maze_switch_in_one_sub_env_leaves_the_others_untouched(four):
    kw = dict(layouts=four, num_envs=3, seed=4, pedestrian_avoidance="sidestep")
    one, other = BatchedSimulator(**kw), BatchedSimulator(**kw)
    one.reset()
    other.reset()
    rng = np.random.default_rng(0)
    for t in range(8):
        actions = rng.integers(0, 4, 3)
        if t == 3:
            current = other.episode_layouts[0].maze
            other.set_maze(0, next(m for m in four if len(m.pedestrians) != len(current.pedestrians)))
        oa, ob = one.step(actions), other.step(actions)
        assert all(np.array_equal(oa[k][1:], ob[k][1:]) for k in oa), t
        assert np.array_equal(one.pedestrian_positions[1:], other.pedestrian_positions[1:]), t


def run(sim, steps, rng, record):
    for _ in range(steps):
        obs = sim.step(rng.integers(0, 4, sim.num_envs))
        record.append((obs, sim.pedestrian_positions, [e.maze.name for e in sim.episode_layouts]))
        done = np.flatnonzero(obs["terminated"][:, 0] | obs["truncated"][:, 0])
        if done.size:
            sim.reset(done)


def test_the_state_restores_exactly_across_maze_draws(four):
    kw = dict(layouts=four, num_envs=3, time_limit=6, pedestrian_avoidance="sidestep")
    sim = BatchedSimulator(seed=1, **kw)
    sim.reset()
    run(sim, 8, np.random.default_rng(0), [])
    copy = BatchedSimulator(seed=99, **kw)
    copy.reset()
    copy.set_state(sim.get_state())
    a, b = [], []
    run(sim, 20, np.random.default_rng(1), a)
    run(copy, 20, np.random.default_rng(1), b)
    for (oa, pa, na), (ob, pb, nb) in zip(a, b):
        assert all(np.array_equal(oa[k], ob[k]) for k in oa) and np.array_equal(pa, pb) and na == nb
    assert len({n for _, _, names in a for n in names}) >= 3  # new mazes were drawn after the restore


def test_random_goals_avoid_each_maze_s_own_pedestrian_waypoints(four):
    sim = BatchedSimulator(layouts=four, num_envs=4, seed=0, body="fast",
                           reset=ResetDistribution(goal="random", min_goal_distance=2.0))
    for _ in range(15):
        sim.reset()
        for e in sim.episode_layouts:
            assert tuple(e.layout.goal) not in {tuple(c) for route in e.maze.pedestrians for c in route.waypoints}


def test_heldout_dynamic_runs_in_one_batch_and_a_stream_sizes_its_pool():
    held = mazes.heldout("heldout_dynamic")[:8]
    sim = on_their_mazes(held, seed=0, body="fast", pedestrian_avoidance="sidestep")
    start = sim.reset()["gps"]
    assert sim.max_pedestrians == 3 and sim.pedestrian_active.all()
    assert len({e.maze.name for e in sim.episode_layouts}) == 8
    walked = np.zeros((8, 3))
    for _ in range(10):
        before = sim.pedestrian_positions
        obs = sim.step(np.full(8, int(Macro.FORWARD)))
        walked += np.linalg.norm(sim.pedestrian_positions - before, axis=-1)
    assert (walked > 1.0).all() and not np.allclose(obs["gps"], start)  # 3 s at 0.5-1.2 m/s
    half = np.array(held[0].size) / 2
    assert (np.abs(sim.pedestrian_positions) < half).all()  # all inside the grid: none parked, none escaped

    stream = BatchedSimulator(layouts=mazes.stream(seed=0, pedestrians=2), num_envs=2, seed=0, body="fast")
    assert stream.max_pedestrians == 2  # as many as the stream's first maze has
    names = set()
    for _ in range(2):
        stream.reset()
        names |= {e.maze.name for e in stream.episode_layouts}
        assert stream.pedestrian_active.all()
    assert len(names) == 4
    mixed = iter([mazes.generate(5, pedestrians=1), mazes.generate(6, pedestrians=2)])
    with pytest.raises(ValueError, match="maze 'gen_s6_[0-9a-f]+' has 2 pedestrians, more than the pool of 1"):
        BatchedSimulator(layouts=mixed, num_envs=1, body="fast").reset()


def test_make_env_takes_layouts_with_pedestrians(four):
    env = make_env(layouts=four, num_envs=2, seed=0, body="fast", max_pedestrians=4, layout_every=2)
    check_env_specs(env)
    assert env.sim.max_pedestrians == 4 and env.sim.layout_every == 2
    td = env.rollout(5)
    assert td["next", "lidar"].shape == (2, 5, 36)


def test_the_gymnasium_adapter_takes_layouts(four):
    env = GuideDogGymEnv(layouts=four[:3], seed=0, body="fast", time_limit=3, render_mode="rgb_array",
                         render_size=64)
    check_env(env, skip_render_check=True)
    frames, names = {}, set()
    for seed in range(6):
        env.reset(seed=seed)
        name = env.sim.episode_layouts[0].maze.name
        names.add(name)
        frames[name] = env.render()
        terminated = truncated = False
        while not (terminated or truncated):
            _, _, terminated, truncated, _ = env.step(int(Macro.FORWARD))
    assert len(names) >= 2
    first, second = list(frames.values())[:2]
    assert not np.array_equal(first, second)  # the drawing shows each episode's own maze
    env.close()


@pytest.mark.parametrize("body", ["quadruped", "fast"])
def test_load_takes_layouts_and_runs_as_the_batched_simulator(four, body):
    layouts = [four[0], four[2], four[3]]
    env = ge.load(seed=3, body=body, layouts=layouts, time_limit=8, pedestrian_avoidance="sidestep")
    sim = BatchedSimulator(layouts=layouts, num_envs=1, seed=3, body=body, time_limit=8,
                           pedestrian_avoidance="sidestep")
    ts, obs = env.reset(), sim.reset()
    rng = np.random.default_rng(2)
    names = set()
    for _ in range(30):
        assert env.task.layout is sim.episode_layouts[0].maze
        names.add(env.task.layout.name)
        action = int(rng.integers(0, BASIC_MACROS))
        ts, obs = env.step(action), sim.step(np.array([action]))
        for key in ("collision", "reached_goal", "timed_out"):
            assert ts.observation[key][0] == obs[key][0, 0], key
        # bit for bit for the quadruped; the fast body's heading and the LiDAR (mj_multiRay against Batch.ray)
        # differ in the last bit
        for key in ("gps", "heading", "goal_vector", "lidar"):
            np.testing.assert_allclose(np.ravel(ts.observation[key]), obs[key][0], rtol=0, atol=1e-9, err_msg=key)
        assert ts.reward == pytest.approx(obs["reward"][0, 0], abs=1e-9)
        np.testing.assert_allclose(env.physics.data.ptr.qpos[env.task._index.ped_qpos], sim.pedestrian_positions[0],
                                   rtol=0, atol=1e-9)
        if ts.last():
            ts, obs = env.reset(), sim.reset()
    assert len(names) >= 2
    with pytest.raises(ValueError, match="max_pedestrians sizes a pool of per-"):
        ge.load("simple", max_pedestrians=2)
