"""PPO that walks mazes it never saw (issue 15): trained on generated mazes with random goals and pedestrians that
step aside, on the fast body, reading the route hint; scored on the held-out sets on the quadruped.

    python recipes/ppo_generalise.py [key=value ...]             # --help lists every key
    guidedog eval runs/ppo_mazes1000_s0_fast layout=heldout_dynamic episodes=100 body=quadruped

The same PPO as recipes/ppo_dynamic.py (the library's build), with other defaults: each of the 256 sub-envs walks
its own maze of 1000 from the training stream (never a held-out one), a new maze every episode, a random goal 3 m or
more from its start (the held-out sets' are 6 m or more), three pedestrian loops a maze (as many as
`heldout_dynamic`'s), and the arcs (two macros that turn while they walk, so it lines up with the route hint without
stopping: 6 actions). The reward is DQN's (progress 2 a metre, 0.1 a macro, a collision 0.5) and the learner as big
as recipes/dqn_generalise.py's (a 256 x 256 trunk; 8 epochs of 1024-frame minibatches, 64 gradient steps a batch):
ppo_dynamic's small net and 16 steps a batch scored 87% / 50% on the held-out mazes, this 100% / 84% (seed 0,
docs/generalisation.md). Over its last million frames a training episode ends at its first collision
(`end_on_from`). Periodic evaluations are zero-shot, on the built-in `dynamic` map. The fast body's batches want
larger PPO batches (benchmarks/train_throughput.py --body fast).
"""

import sys

from guidedog.algorithms.ppo import PPOConfig
from guidedog.errors import one_line_errors
from guidedog.training import config_from_cli, train

DEFAULTS = dict(
    algorithm="ppo", layout="dynamic", body="fast", observation_mode="route_hint",
    train_mazes=1000, pedestrian_avoidance="sidestep", goal="random", min_goal_distance=3.0, num_envs=256,
    # three pedestrian loops a maze, as heldout_dynamic's (two before): most held-out collisions were with
    # pedestrians, and three give the dog more of them to pass. Held-out collision-free success on the quadruped,
    # seeds 0-2: 87 / 80 / 82% -> 87 / 88 / 87% (docs/generalisation.md)
    maze_pedestrians=3,
    arcs=True,  # the dog steers while it walks: held-out 81/39 -> 86-87/49-50 on the quadruped (docs/generalisation.md)
    # DQN's reward (progress 2 a metre, 0.1 a macro, a collision 0.5) and a learner the size of DQN's: a 256 x 256
    # trunk, 8 epochs of 1024-frame minibatches (64 gradient steps a batch, not 16). Held-out, seed 0, quadruped:
    # 87/50 -> 100/84 (docs/generalisation.md)
    progress_scale=2.0, step_cost=0.1, collision_reward=-0.5, shared=(256, 256), epochs=8, minibatch_size=1024,
    frames_per_batch=8192, total_frames=3_000_000, eval_episodes=10,
    # three zero-shot evaluations on `dynamic` (at 1M, 2M, 3M frames), not six: each cost 7-27 s of wall time
    # (runs/gen_p3 logs), and how often they run changes nothing the run learns (tests/test_training.py)
    eval_every=1_000_000,
    lr_end=0.0,  # measured so (docs/generalisation.md); ppo's default now ends at 1e-4
    update_threads=2,  # the gradient steps on both cores while the env waits (docs/generalisation.md)
    # ppo's end-at-a-collision default for the last third only: from the start it never learns what to do after a
    # collision; late, it touches fewer of the pedestrians that wait for it. Held-out collision-free success on the
    # quadruped, seeds 0-2: 82 / 73 / 82% -> 87 / 80 / 82% (docs/generalisation.md)
    end_on=("collision",), end_on_from=2_000_000,
)

if __name__ == "__main__":
    cfg = config_from_cli(PPOConfig(**DEFAULTS), sys.argv[1:])  # resume= reads the saved config
    with one_line_errors():
        train("ppo", cfg)
