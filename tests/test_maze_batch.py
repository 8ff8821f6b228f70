"""A different maze in every sub-env of one batch: walls switched per simulation, no recompilation."""

import mujoco
import numpy as np
import pytest
from torchrl.envs.utils import check_env_specs

from guidedog.envs import make_env, mazes
from guidedog.envs.arena import wall_boxes
from guidedog.envs.gait import Macro
from guidedog.envs.simulator import BatchedSimulator


@pytest.fixture(scope="module")
def three():
    return [mazes.generate(s) for s in (1, 2, 3)]


def lidar_at(sim, i, xy, yaw):
    sim.place_robot([i], xy, yaw)
    sim.batch.forward()
    ids = np.array([i])
    return sim._cast_lidar(ids, sim._xpos[ids, sim.index.torso_body], np.array([yaw]))


def test_each_sub_env_sees_its_own_maze_as_a_one_maze_world_does(three):
    sim = BatchedSimulator(layouts=three, num_envs=6, seed=0)
    obs = sim.reset()
    names = {e.maze.name for e in sim.episode_layouts}
    assert len(names) >= 2  # six draws over three mazes
    for i in range(6):
        maze = sim.episode_layouts[i].maze
        single = BatchedSimulator(maze, num_envs=1, seed=0)  # merged wall boxes, compiled for this maze
        single.reset()
        xy, yaw = obs["gps"][i], float(np.arctan2(obs["heading"][i, 1], obs["heading"][i, 0]))
        assert np.array_equal(lidar_at(sim, i, xy, yaw), lidar_at(single, 0, xy, yaw))
        assert obs["geodesic_distance"][i, 0] == pytest.approx(float(maze.geodesic_distance(xy)))


def test_collisions_follow_each_sub_env_s_walls(three):
    a, b = three[0], three[1]
    cells = [(r, c) for r in range(1, 19) for c in range(1, 18)
             if not a.walls[r, c] and not b.walls[r, c] and a.walls[r, c + 1] and not b.walls[r, c + 1]
             and not b.walls[r, c + 2]]
    r, c = cells[0]  # free in both; its east neighbour a wall in maze a only
    xy = a.cell_to_world((r, c))
    # compiled with maze a and sub-env 1 switched to b (that wall gone), or compiled with b and sub-env 0 switched
    # to a (a wall where none compiled: the pool's boxes move, and their bounding-volume tree is refitted)
    for compiled, switched in ((a, (1, b)), (b, (0, a))):
        sim = BatchedSimulator(layouts=[compiled], num_envs=2, seed=0, max_wall_boxes=32)
        sim.reset()
        sim.set_maze(*switched)
        collided = np.zeros(2, dtype=bool)
        for i in range(2):
            sim.place_robot([i], xy, 0.0)  # facing east (+x)
        for _ in range(6):
            collided |= sim.step(np.full(2, int(Macro.FORWARD)))["collision"][:, 0]
        assert collided.tolist() == [True, False], compiled.name


def test_switching_one_sub_env_leaves_the_others_untouched(three):
    kw = dict(layouts=three, num_envs=3, seed=4)
    one, other = BatchedSimulator(**kw), BatchedSimulator(**kw)
    one.reset()
    other.reset()
    rng = np.random.default_rng(0)
    for t in range(8):
        actions = rng.integers(0, 4, 3)
        if t == 3:
            other.set_maze(0, three[(three.index(other.episode_layouts[0].maze) + 1) % 3])
        oa, ob = one.step(actions), other.step(actions)
        assert all(np.array_equal(oa[k][1:], ob[k][1:]) for k in oa), t


def test_a_new_maze_every_k_episodes_from_a_stream_and_clear_errors(three):
    sim = BatchedSimulator(layouts=mazes.stream(seed=3), num_envs=1, seed=0, layout_every=2)
    names = []
    for _ in range(6):
        sim.reset()
        names.append(sim.episode_layouts[0].maze.name)
    assert names[0::2] == names[1::2] and len(set(names)) == 3
    with pytest.raises(ValueError, match="'dynamic' has 5 pedestrians, more than the pool of 2 pedestrian bodies"):
        BatchedSimulator(layouts=["dynamic"], num_envs=2, max_pedestrians=2)
    with pytest.raises(ValueError, match="max_pedestrians sizes a pool of per-"):
        BatchedSimulator("simple", max_pedestrians=2)
    assert sim.mazes.max_wall_boxes == 32  # a stream's pool; a list's is the most boxes one of its mazes needs
    assert BatchedSimulator(layouts=three, num_envs=1).mazes.max_wall_boxes == max(
        len(wall_boxes(m.walls)) for m in three)
    with pytest.raises(ValueError, match=r"'gen_s1' needs 18 wall boxes, more than the pool of 4: raise max_wall"):
        BatchedSimulator(layouts=three, num_envs=1, max_wall_boxes=4)
    with pytest.raises(ValueError, match="max_wall_boxes sizes a pool of per-"):
        BatchedSimulator("simple", max_wall_boxes=4)
    with pytest.raises(ValueError, match="layouts must be a list of layouts or an iterator"):
        BatchedSimulator(layouts="simple")
    with pytest.raises(ValueError, match="compiled one maze"):
        BatchedSimulator("simple").set_maze(0, three[0])


def test_the_torchrl_env_takes_layouts_and_its_state_restores_exactly(three):
    env = make_env(layouts=three, num_envs=4, seed=0)
    check_env_specs(env)
    sim = env.sim
    sim.reset()
    copy = BatchedSimulator(layouts=three, num_envs=4, seed=9)
    copy.reset()
    copy.set_state(sim.get_state())
    assert [e.maze.to_text() for e in copy.episode_layouts] == [e.maze.to_text() for e in sim.episode_layouts]
    actions = np.array([0, 1, 2, 0])
    for _ in range(3):
        oa, ob = sim.step(actions), copy.step(actions)
        assert all(np.array_equal(oa[k], ob[k]) for k in oa)


@pytest.mark.parametrize("pool", [0, 24])
def test_the_wall_tree_refit_rebuilds_the_bounding_volumes_mujoco_compiles(three, pool):
    """Moving a pool's boxes needs their bounding-volume tree refitted (else MuJoCo's midphase misses walls that
    moved in): refitted from scratch, the tree matches the one MuJoCo compiled, merged boxes or pool alike."""
    from dm_control import mjcf

    from guidedog.envs.world import WallTree, World

    world = World(three[0], wall_pool=pool)
    model = mjcf.Physics.from_mjcf_model(world.mjcf_model).model.ptr
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, world.arena.walls_body.full_identifier)
    tree = WallTree.from_model(model, body)
    nodes = slice(model.body_bvhadr[body], model.body_bvhadr[body] + model.body_bvhnum[body])
    compiled = model.bvh_aabb[nodes].copy()
    model.bvh_aabb[nodes] = 0.0
    tree.refit(model.bvh_aabb, model.geom_pos, model.geom_size)
    np.testing.assert_allclose(model.bvh_aabb[nodes], compiled, rtol=0, atol=1e-12)
