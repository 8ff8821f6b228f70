"""Where a policy's collisions happen: next to a pedestrian or away from every pedestrian (at a wall).

    python benchmarks/contacts.py RUN [--episodes 25] [--checkpoint last] [--detail] [--handler]

Plays the run's greedy policy from the fixed start for ``--episodes`` episodes (one per sub-env, the evaluation
seeds of ``guidedog eval``) and, at every macro with a collision, measures the centre distance from the dog to
the nearest pedestrian (its body is 0.2 m in radius; the dog's legs reach beyond its centre by a few tenths of a
metre): a collision with a pedestrian that close is likely a contact with it, one with none within a metre is a
wall. A proxy: the contact sensors do not say what the dog touched. Prints the collision macros per episode
and the distances; ``--detail`` also prints one line per collision macro: the episode, the macro, which
pedestrian was nearest, its distance, its bearing from the dog's heading (degrees, counter-clockwise), how far
it moved in that macro (0: it stopped for the dog) and the macro the dog chose.

``--handler`` (issue 16; a run trained without the handler walks with one, its observation unchanged) does the
same for the handler's collisions: at every macro where the handler touched something, the centre distance from
the handler to the nearest pedestrian (bodies 0.2 m each: under 0.5 m it is likely that pedestrian, else a wall),
and the maze cells where they happen, most first: a handler that keeps hitting one doorway edge shows up as one
cell. Episodes free of handler collisions are what team success needs.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from guidedog.training.evaluation import load_run

NEAR_HANDLER = 0.5  # m, handler centre to pedestrian centre: bodies of 0.2 m each, so closer is likely a contact


def greedy_steps(run, n: int):
    """Play ``run``'s greedy policy in its ``n`` sub-envs until every first episode ends: yields ``(macro, td,
    finished)`` after each step (``td["action"]``, ``td["next"]``; ``finished``: the sub-envs whose episode ended
    before this macro, whose events no longer count), then closes the env."""
    env = run.env
    td = env.reset()
    finished = np.zeros(n, dtype=bool)
    try:
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            for macro in range(env.base_env.sim.events_cfg.time_limit):
                td = env.step(run.parts.greedy(td))
                yield macro, td, finished.copy()
                finished |= td["next", "done"].reshape(-1).numpy()
                if finished.all():
                    break
                td = step_mdp(td)
    finally:
        env.close()


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run")
    parser.add_argument("--episodes", type=int, default=25)
    parser.add_argument("--checkpoint", default="last", choices=("last", "best"))
    parser.add_argument("--detail", action="store_true", help="one line per collision macro")
    parser.add_argument("--handler", action="store_true", help="the handler's collisions (the handler on)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.handler:
        return handler_contacts(args)
    n = args.episodes
    run = load_run(args.run, args.checkpoint, num_envs=n)
    sim = run.env.base_env.sim
    per_episode, distances, details = np.zeros(n, dtype=int), [], []
    before = sim.pedestrian_positions.reshape(n, -1, 2).copy()
    for macro, td, finished in greedy_steps(run, n):
        action = td["action"].reshape(n, -1)
        action = (action.argmax(-1) if action.shape[-1] > 1 else action[:, 0]).numpy()
        nxt = td["next"]
        collided = nxt["collision"].reshape(-1).numpy().astype(bool) & ~finished
        dog = nxt["gps"].reshape(n, -1).numpy()[:, :2]
        heading = nxt["heading"].reshape(n, -1).numpy()
        yaw = np.arctan2(heading[:, 1], heading[:, 0]) if heading.shape[1] == 2 else heading[:, 0]
        peds = sim.pedestrian_positions.reshape(n, -1, 2).copy()
        gap = np.linalg.norm(peds - dog[:, None, :], axis=-1)
        which = gap.argmin(axis=1)
        distances += gap.min(axis=1)[collided].tolist()
        for i in np.flatnonzero(collided):
            rel = peds[i, which[i]] - dog[i]
            bearing = (np.degrees(np.arctan2(rel[1], rel[0]) - yaw[i]) + 180) % 360 - 180
            moved = np.linalg.norm(peds[i, which[i]] - before[i, which[i]])
            details.append((i, macro, which[i], gap[i, which[i]], bearing, moved, action[i]))
        before = peds
        per_episode += collided
    d = np.array(distances)
    print(f"collision macros per episode: {per_episode.tolist()}")
    print(f"{len(d)} collision macros; nearest pedestrian within 0.45 m: {(d < 0.45).sum()}, 0.45-0.7 m: "
          f"{((d >= 0.45) & (d < 0.7)).sum()}, farther: {(d >= 0.7).sum()}")
    print("distances (m):", np.round(np.sort(d), 2).tolist())
    if args.detail:
        for episode, macro, which, gap, bearing, moved, action in details:
            print(f"episode {episode:2d} macro {macro:3d} pedestrian {which} at {gap:.2f} m, bearing {bearing:4.0f} "
                  f"deg, moved {moved:.3f} m, action {action}")


def handler_contacts(args) -> None:
    """``--handler``: per episode the handler's collision macros; per macro the nearest pedestrian's distance and
    the handler's cell."""
    n = args.episodes
    run = load_run(args.run, args.checkpoint, num_envs=n, handler=True)
    sim = run.env.base_env.sim
    per_episode, details = np.zeros(n, dtype=int), []
    for macro, td, finished in greedy_steps(run, n):
        hit = td["next", "handler_collision"].reshape(-1).numpy().astype(bool) & ~finished
        handler = sim.handler_positions
        gap = np.linalg.norm(sim.pedestrian_positions.reshape(n, -1, 2) - handler[:, None], axis=-1).min(axis=1)
        cells = sim.layout.world_to_cell(handler)
        details += [(i, macro, gap[i], tuple(int(c) for c in cells[i]), handler[i]) for i in np.flatnonzero(hit)]
        per_episode += hit
    near = np.array([d[2] < NEAR_HANDLER for d in details], dtype=bool)
    print(f"handler collision macros per episode: {per_episode.tolist()}; episodes without one: "
          f"{(per_episode == 0).sum()} of {n}")
    print(f"{len(details)} handler collision macros; nearest pedestrian within {NEAR_HANDLER} m of the handler: "
          f"{near.sum()}, farther (a wall): {(~near).sum()}")
    places = Counter((d[3], bool(ped)) for d, ped in zip(details, near, strict=True))
    print("cells (row, col) with the most, (w: wall, p: pedestrian):",
          ", ".join(f"{cell}{'p' if ped else 'w'} x{k}" for (cell, ped), k in places.most_common(10)))
    if args.detail:
        for episode, macro, gap, cell, xy in details:
            print(f"episode {episode:2d} macro {macro:3d} handler at ({xy[0]:.2f}, {xy[1]:.2f}) m, cell {cell}, "
                  f"nearest pedestrian {gap:.2f} m")


if __name__ == "__main__":
    main()
