"""PPO that walks mazes it never saw without a map (issue 15's `map_free` row): no position, no route hint, only
LiDAR, the egocentric goal vector and its own motion, and an LSTM to remember what it passed.

    python recipes/ppo_map_free.py [key=value ...]                # --help lists every key
    guidedog eval runs/ppo_mazes1000_s0_fast_map_free layout=heldout_dynamic episodes=100 body=quadruped

recipes/ppo_generalise.py's world and learner (1000 training mazes, random goals, three pedestrian loops, the arcs,
a 256 x 256 trunk, 8 epochs of 1024-frame minibatches, 3M fast-body frames, episodes ending at a collision over
the last million), with three changes:
- ``observation_mode=map_free``: the route hint dropped.
- ``recurrent=lstm``: TorchRL's LSTMModule after the trunk, its state carried through the collector and reset at
  every episode start (:mod:`guidedog.modules.recurrent`).
- a start-goal curriculum: a training episode starts on a random cell of the A* route to its goal with a probability
  annealed from 1 to 0 over the first 2M frames, so the first goals are a corridor or two away. Without it the
  same LSTM reached its goal in 13-23% of training episodes over 3M frames and 0% at every evaluation; with it,
  73-83% by 1.5M frames (docs/generalisation.md).
And a fourth, since the twenty-eighth session: ``novelty_reward=0.1``, an episodic count-based exploration bonus
(:class:`~guidedog.envs.transforms.NoveltyReward`): every held-out failure was a lost dog timing out, and paying
it for squares it has not been to this episode made it explore instead of turning where it stood.
Held-out, quadruped (100 `heldout_dynamic` mazes), seeds 0-2: 79 / 80 / 78% success, 54 / 49 / 45%
collision-free (without the bonus: 72 / 60 / 69%, 36 / 35 / 35%; the target is 80% / 60%: missed;
docs/generalisation.md). And a fifth, since the thirty-second session: ``visit_memory=3``, the bonus's visit counts
as a 3 x 3 patch in the observation: seeds 0-2 84 / 83 / 89% success, 63 / 47 / 56% collision-free (85.3% /
55.3%: success met, collision-free still missed). And a sixth, since the thirty-fifth session:
``lidar_proximity=1.0``, the LiDAR's near field (``1 - range / 1 m`` per beam) as its own input
(:class:`~guidedog.envs.transforms.LidarProximity`): seeds 0-2 85 / 93 / 72% success, 79 / 82 / 61% collision-free
(83.3% / 74.0%: both targets met as a mean of 3 seeds), 1528, 1480 and 1454 s a run alone on 2 cores, the LSTM
run by :class:`~guidedog.modules.sequence_lstm.SequenceLSTMModule` (docs/generalisation.md).
"""

import runpy
import sys
from pathlib import Path

from guidedog.algorithms.ppo import PPOConfig
from guidedog.errors import one_line_errors
from guidedog.training import config_from_cli, train

DEFAULTS = dict(
    runpy.run_path(str(Path(__file__).with_name("ppo_generalise.py")))["DEFAULTS"],  # its world and learner
    observation_mode="map_free", recurrent="lstm",
    curriculum_cells="route", curriculum_start=1.0, curriculum_end=0.0, curriculum_frames=2_000_000,
    # an episodic exploration bonus, 0.1 / sqrt(macros ended in this 0.5 m square this episode): held-out on the
    # quadruped, seeds 0-2, 72 / 60 / 69% -> 79 / 80 / 78% success, 36 / 35 / 35% -> 54 / 49 / 45% collision-free
    novelty_reward=0.1,
    # the bonus's visit counts as a 3 x 3 egocentric patch in the observation: held-out on the quadruped, seeds 0-2,
    # 79 / 80 / 78% -> 84 / 83 / 89% success, 54 / 49 / 45% -> 63 / 47 / 56% collision-free (docs/generalisation.md)
    visit_memory=3,
    # the LiDAR's near field as its own input: held-out on the quadruped, seeds 0-2, 84 / 83 / 89% -> 85 / 93 / 72%
    # success, 63 / 47 / 56% -> 79 / 82 / 61% collision-free (the rule set before the runs: docs/generalisation.md)
    lidar_proximity=1.0,
)

if __name__ == "__main__":
    cfg = config_from_cli(PPOConfig(**DEFAULTS), sys.argv[1:])  # resume= reads the saved config
    with one_line_errors():
        train("ppo", cfg)
