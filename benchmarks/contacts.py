"""Where a policy's collisions happen: what the dog touched (a wall or a pedestrian), and how near the pedestrians were.

    python benchmarks/contacts.py RUN [--episodes 25] [--layout MAP_OR_SET] [--checkpoint last] [--body B]
        [--detail] [--handler]

Plays the run's greedy policy for ``--episodes`` episodes, one per sub-env, on the evaluation seeds of ``guidedog
eval``: from the fixed start of the run's map (or ``--layout``'s), or, with ``--layout heldout_dynamic`` (or
``heldout_static``), one episode on each of the set's first ``--episodes`` mazes, each from its own start to its
own goal, the episodes ``guidedog eval RUN layout=heldout_dynamic`` plays. At every macro with a collision it
reads what the dog touched from the world's two contact sensors (the simulator's ``touched``: the walls, the
crowd) and the centre distance from the dog to the nearest pedestrian. Prints the collision macros per episode,
the episodes with a collision by what they touched, and the macros by kind; ``--detail`` also prints one line per
collision macro: the episode, the macro, what was touched, which pedestrian was nearest, its distance, its bearing
from the dog's heading (degrees, counter-clockwise), how far it moved in that macro (0: it stopped for the dog)
and the macro the dog chose.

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

from guidedog.envs import mazes
from guidedog.envs.world import CONTACT_KINDS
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
    parser.add_argument("--layout", default=None, help="a map, or a held-out set: one episode on each of its first "
                        "--episodes mazes (default: the run's map)")
    parser.add_argument("--body", default=None, help="quadruped or fast (default: the run's evaluation body)")
    parser.add_argument("--detail", action="store_true", help="one line per collision macro")
    parser.add_argument("--handler", action="store_true", help="the handler's collisions (the handler on)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.handler:
        return handler_contacts(args)
    n = args.episodes
    run = load_run(args.run, args.checkpoint, body=args.body, **world_of(args.layout, n))
    sim = run.env.base_env.sim
    n = sim.num_envs
    per_kind = {kind: np.zeros(n, dtype=int) for kind in CONTACT_KINDS}
    per_episode = np.zeros(n, dtype=int)
    distances, details = [], []
    before = sim.pedestrian_positions.reshape(n, -1, 2).copy()
    for macro, td, finished in greedy_steps(run, n):
        action = td["action"].reshape(n, -1)
        action = (action.argmax(-1) if action.shape[-1] > 1 else action[:, 0]).numpy()
        nxt = td["next"]
        collided = nxt["collision"].reshape(-1).numpy().astype(bool) & ~finished
        touched = {kind: hit & ~finished for kind, hit in sim.touched.items()}
        dog = nxt["gps"].reshape(n, -1).numpy()[:, :2]
        heading = nxt["heading"].reshape(n, -1).numpy()
        yaw = np.arctan2(heading[:, 1], heading[:, 0]) if heading.shape[1] == 2 else heading[:, 0]
        peds = sim.pedestrian_positions.reshape(n, -1, 2).copy()
        gap = np.linalg.norm(peds - dog[:, None, :], axis=-1)
        which = gap.argmin(axis=1)
        distances += gap.min(axis=1)[collided].tolist()
        per_episode += collided
        for i in np.flatnonzero(collided):
            rel = peds[i, which[i]] - dog[i]
            bearing = (np.degrees(np.arctan2(rel[1], rel[0]) - yaw[i]) + 180) % 360 - 180
            moved = np.linalg.norm(peds[i, which[i]] - before[i, which[i]])
            kinds = "+".join(kind for kind in CONTACT_KINDS if touched[kind][i])
            details.append((i, macro, kinds, which[i], gap[i, which[i]], bearing, moved, action[i]))
        before = peds
        for kind in CONTACT_KINDS:
            per_kind[kind] += touched[kind]
    walls, crowd = per_kind["walls"] > 0, per_kind["crowd"] > 0
    print(f"collision macros per episode: {per_episode.tolist()}")
    print(f"{n} episodes; with a collision: {(walls | crowd).sum()} (walls only {(walls & ~crowd).sum()}, "
          f"pedestrians only {(crowd & ~walls).sum()}, both {(walls & crowd).sum()})")
    for kind, label in (("walls", "wall"), ("crowd", "pedestrian")):
        print(f"{label} contact macros: {per_kind[kind].sum()}; per episode {per_kind[kind].tolist()}")
    d = np.array(distances)
    print(f"{len(d)} collision macros; nearest pedestrian within 0.45 m: {(d < 0.45).sum()}, 0.45-0.7 m: "
          f"{((d >= 0.45) & (d < 0.7)).sum()}, farther: {(d >= 0.7).sum()}")
    if args.detail:
        for episode, macro, kinds, which, gap, bearing, moved, action in details:
            print(f"episode {episode:2d} macro {macro:3d} touched {kinds:<11} pedestrian {which} at {gap:.2f} m, "
                  f"bearing {bearing:4.0f} deg, moved {moved:.3f} m, action {action}")


def world_of(layout: str | None, n: int) -> dict:
    """``load_run``'s world arguments: ``n`` sub-envs on a map (None: the run's own), or the first ``n`` mazes of a
    held-out set, one each."""
    if layout in mazes.HELDOUT_SETS:
        return {"mazes": mazes.heldout(layout)[:n]}
    return {"layout": layout, "num_envs": n}


def handler_contacts(args) -> None:
    """``--handler``: per episode the handler's collision macros; per macro the nearest pedestrian's distance and
    the handler's cell."""
    n = args.episodes
    run = load_run(args.run, args.checkpoint, body=args.body, handler=True, **world_of(args.layout, n))
    sim = run.env.base_env.sim
    n = sim.num_envs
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
