"""Random goals per episode: each sub-env walks to its own goal, drawn at reset; evaluation keeps the layout's."""

import numpy as np
import pytest

from guidedog.envs.events import egocentric
from guidedog.envs.simulator import BatchedSimulator, ResetDistribution
from guidedog.logging import read_records
from guidedog.training import Hook, train


def random_goal_sim(num_envs=8, seed=0, **reset):
    return BatchedSimulator("simple", num_envs=num_envs, seed=seed,
                            reset=ResetDistribution(goal="random", **reset))


def test_each_sub_env_draws_its_own_goal_and_observes_it():
    sim = random_goal_sim(min_goal_distance=6.0)
    obs = sim.reset()
    goals = sim.goal_xy
    assert len({tuple(g) for g in goals}) >= 6  # 8 draws over ~100 candidate cells
    from_start = sim.layout.distance_from(sim.layout.start) * sim.layout.cell_size
    cells = sim.layout.world_to_cell(goals)
    assert all(from_start[r, c] >= 6.0 for r, c in cells)
    heading = np.arctan2(obs["heading"][:, 1], obs["heading"][:, 0])
    assert np.allclose(obs["goal_vector"], egocentric(goals - obs["gps"], heading))
    for i, (r, c) in enumerate(cells):  # geodesic to its own goal: the start's distance on that goal's map
        own = sim.episode_layouts[i].layout
        assert tuple(own.goal) == (r, c)
        assert obs["geodesic_distance"][i, 0] == pytest.approx(float(own.geodesic_distance(obs["gps"][i])))
    sim.place_robot([3], goals[3], 0.0)
    out = sim.step(np.full(8, 3, dtype=np.int64))  # WAIT
    assert out["reached_goal"][:, 0].tolist() == [i == 3 for i in range(8)]


def test_a_new_goal_each_episode_and_an_impossible_distance_is_a_clear_error():
    sim = random_goal_sim(num_envs=1)
    goals = set()
    for _ in range(6):
        sim.reset()
        goals.add(tuple(sim.goal_xy[0]))
    assert len(goals) >= 4
    with pytest.raises(ValueError, match="no free cell lies 99.0 m or more from the start"):
        random_goal_sim(min_goal_distance=99.0).reset()


def test_random_goals_survive_a_state_restore():
    a, b = random_goal_sim(seed=1), random_goal_sim(seed=7)
    a.reset()
    b.reset()
    b.set_state(a.get_state())
    assert np.array_equal(a.goal_xy, b.goal_xy)
    actions = np.zeros(8, dtype=np.int64)
    oa, ob = a.step(actions), b.step(actions)
    assert all(np.array_equal(oa[k], ob[k]) for k in oa)


def test_training_on_random_goals_evaluates_on_the_layouts_goal(tmp_path):
    seen = {}

    class Goals(Hook):
        def on_batch(self, trainer, batch):  # after the collector's reset
            seen["train"] = trainer.env.base_env.sim.goal_xy

        def on_end(self, trainer):  # after the evaluations' resets
            seen["eval"] = trainer.hook_named("evaluation").env.base_env.sim.goal_xy

    train("ppo", layout="simple", goal="random", total_frames=128, frames_per_batch=64, minibatch_size=32, epochs=1,
          num_envs=8, time_limit=6, eval_episodes=2, curriculum_start=0.0, curriculum_end=0.0, progress=False,
          media=False, run_dir=str(tmp_path), hooks=[Goals()])
    layout_goal = tuple(BatchedSimulator("simple").layout.goal_xy)
    assert len({tuple(g) for g in seen["train"]}) > 1 and {tuple(g) for g in seen["eval"]} == {layout_goal}
    starts = {r["start_distance"] for r in read_records(tmp_path / "episodes.csv")}
    assert len(starts) > 1  # the same fixed start, different goals: different distances to go
