"""DQN that walks mazes it never saw (issue 15): the route-hint world of recipes/ppo_generalise.py, learnt from
replay by a double-DQN; scored on the held-out sets on the quadruped.

    python recipes/dqn_generalise.py [key=value ...]             # --help lists every key
    guidedog eval runs/dqn_mazes1000_s0_fast layout=heldout_dynamic episodes=100 body=quadruped

The world is ppo_generalise's: each of the 256 sub-envs walks its own maze of 1000 from the training stream (never
a held-out one), a new maze every episode, a random goal 3 m or more from its start, two pedestrian loops a maze
that step aside, the fast body, the route hint and the arcs (6 actions). The learner is the library's DQN (the
same build as recipes/dqn_dynamic.py) with its reward (progress 2 a metre, 0.1 a macro: a greedy argmax stalls on
WAIT unless waiting costs more than walking, docs/results.md) and a collision costing 0.5. Sized for 256 sub-envs:
4 macro-steps of each per batch (1024 frames), 16 gradient steps of 512 on it (8 replays of every frame), a
500k-transition buffer, the target network copied every 20k frames, epsilon from 1 to 0.05 over the first 600k.
Periodic evaluations are zero-shot, on the built-in `dynamic` map.
"""

import sys

from guidedog.algorithms.dqn import DQNConfig
from guidedog.errors import one_line_errors
from guidedog.training import config_from_cli, train

DEFAULTS = dict(
    algorithm="dqn", layout="dynamic", body="fast", observation_mode="route_hint",
    train_mazes=1000, maze_pedestrians=2, pedestrian_avoidance="sidestep", goal="random", min_goal_distance=3.0,
    arcs=True, collision_reward=-0.5, num_envs=256,
    frames_per_batch=1024, updates_per_batch=16, batch_size=512, replay_size=500_000, learning_starts=20_000,
    target_update=20_000, eps_frames=600_000, total_frames=3_000_000, eval_every=500_000, eval_episodes=10,
)

if __name__ == "__main__":
    cfg = config_from_cli(DQNConfig(**DEFAULTS), sys.argv[1:])  # resume= reads the saved config
    with one_line_errors():
        train("dqn", cfg)
