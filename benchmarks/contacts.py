"""Where a policy's collisions happen: next to a pedestrian or away from every pedestrian (at a wall).

    python benchmarks/contacts.py RUN [--episodes 25] [--checkpoint last]

Plays the run's greedy policy from the fixed start for ``--episodes`` episodes (one per sub-env, the evaluation
seeds of ``guidedog eval``) and, at every macro with a collision, measures the centre distance from the dog to
the nearest pedestrian (its body is 0.2 m in radius; the dog's legs reach beyond its centre by a few tenths of a
metre): a collision with a pedestrian that close is likely a contact with it, one with none within a metre is a
wall. A proxy: the contact sensors do not say what the dog touched. Prints the collision macros per episode
and the distances.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from guidedog.training.evaluation import load_run


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run")
    parser.add_argument("--episodes", type=int, default=25)
    parser.add_argument("--checkpoint", default="last", choices=("last", "best"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    n = args.episodes
    run = load_run(args.run, args.checkpoint, num_envs=n)
    env, sim = run.env, run.env.base_env.sim
    td = env.reset()
    per_episode, distances = np.zeros(n, dtype=int), []
    finished = np.zeros(n, dtype=bool)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(sim.events_cfg.time_limit):
            td = env.step(run.parts.greedy(td))
            nxt = td["next"]
            collided = nxt["collision"].reshape(-1).numpy().astype(bool) & ~finished
            dog = nxt["gps"].reshape(n, -1).numpy()[:, :2]
            peds = sim.pedestrian_positions.reshape(n, -1, 2)
            nearest = np.linalg.norm(peds - dog[:, None, :], axis=-1).min(axis=1)
            distances += nearest[collided].tolist()
            per_episode += collided
            finished |= nxt["done"].reshape(-1).numpy()
            if finished.all():
                break
            td = step_mdp(td)
    env.close()
    d = np.array(distances)
    print(f"collision macros per episode: {per_episode.tolist()}")
    print(f"{len(d)} collision macros; nearest pedestrian within 0.45 m: {(d < 0.45).sum()}, 0.45-0.7 m: "
          f"{((d >= 0.45) & (d < 0.7)).sum()}, farther: {(d >= 0.7).sum()}")
    print("distances (m):", np.round(np.sort(d), 2).tolist())


if __name__ == "__main__":
    main()
