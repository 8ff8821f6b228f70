"""Calibrate the fast body against the quadruped, and check it (issue 14, part 3).

Both bodies run in the same world code (``BatchedSimulator(body=...)``) on an open 30 x 30 m floor, far from its
walls, playing the same random macro sequences. Per (previous macro, macro), the macro's forward displacement,
lateral displacement and yaw change in the frame of its start are averaged.

- the footprint (always): per bearing in the dog's frame (every 15 degrees), how far the body's contact geoms
  reach from its centre (their support functions), the farthest over each of 300 random macros, averaged; the
  quadruped's against the fast body's, within 2 cm at every bearing (the box is what the quadruped touches with).
- ``--arcs``: the world with arcs (6 macros, ``GaitConfig(arcs=True)``): fits and checks the ``_ARC_*`` tables.
- ``--fit``: prints the quadruped's means and standard deviations as the Python arrays ``_MEAN`` / ``_STD`` of
  ``guidedog/envs/fast_body.py`` (paste them there), and the contact tables ``_CONTACT_MEAN`` / ``_CONTACT_STD``:
  random macros from random free cells of 6 training-stream mazes, the macros that start in contact (the macro
  before collided), per (previous, macro): the quadruped's mean plus one correction (the quadruped's mean minus
  what the fast body realises commanding it, walls included), and the quadruped's spread.
- in contact (always, informative): per macro, the mean displacement of macros that start in contact, and the
  share of macros that collide, quadruped against fast body, same protocol.
- the check (always): mean forward displacement and mean yaw change of every (previous, macro) pair of the fast
  body within 5% of the quadruped's (pairs whose quadruped mean is under 1 cm or 1 degree are compared in
  absolute terms: within 5 mm / 0.5 degree), and the scripted A* follower's median steps to the goal on
  ``simple`` and ``dynamic`` within 10% between the bodies (``--episodes`` seeds each).

Prints PASS/FAIL per figure and exits non-zero if any fails.

    .venv/bin/python benchmarks/fast_body.py [--fit] [--arcs] [--sims 256] [--macros 60] [--episodes 16]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # dm_control probes a GL backend on import

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import guidedog.envs as ge  # noqa: E402
from guidedog.envs import GaitConfig, Layout, Macro  # noqa: E402
from guidedog.envs.events import egocentric  # noqa: E402
from guidedog.envs.robot import ROBOT_GEOM_GROUP  # noqa: E402

OPEN_SIZE = 60  # cells of 0.5 m: a 30 m square, the robots start at its centre, 15 m from any wall
RESULTS: list[bool] = []
WORLD: dict = {}  # world options of every sim here: {"arcs": True} with --arcs


def open_floor() -> Layout:
    rows = ["#" * OPEN_SIZE] + ["#" + "." * (OPEN_SIZE - 2) + "#"] * (OPEN_SIZE - 2) + ["#" * OPEN_SIZE]
    mid = OPEN_SIZE // 2
    rows[mid] = rows[mid][:mid] + "S" + rows[mid][mid + 1:]
    rows[mid + 4] = rows[mid + 4][:mid] + "G" + rows[mid + 4][mid + 1:]
    return Layout.from_text("\n".join(rows), shape=(OPEN_SIZE, OPEN_SIZE), name="open_floor")


def yaw_of(obs: dict) -> np.ndarray:
    return np.arctan2(obs["heading"][:, 1], obs["heading"][:, 0])


def move_between(before: dict, after: dict) -> np.ndarray:
    """(N, 3) forward, lateral and yaw change from observation ``before`` to ``after``, in ``before``'s frame."""
    shift = egocentric(after["gps"] - before["gps"], yaw_of(before))
    return np.column_stack([shift, np.angle(np.exp(1j * (yaw_of(after) - yaw_of(before))))])


def world_macros() -> tuple[Macro, ...]:
    """The macros of the world here (its gait's: 6 with --arcs, else 4)."""
    return GaitConfig(**WORLD).macros


def macro_moves(body: str, actions: np.ndarray, seed: int = 0) -> np.ndarray:
    """Play ``actions`` (sims, macros) from the open floor's start; returns (sims, macros, 3) forward, lateral,
    yaw change of each macro in its start frame."""
    sims, macros = actions.shape
    sim = ge.BatchedSimulator(open_floor(), num_envs=sims, seed=seed, body=body, time_limit=macros + 1, **WORLD)
    obs = sim.reset()
    moves = np.zeros((sims, macros, 3))
    for k in range(macros):
        before, obs = obs, sim.step(actions[:, k])
        if obs["collision"].any() or obs["fell"].any():
            raise RuntimeError(f"{body}: a robot collided or fell on the open floor at macro {k}")
        moves[:, k] = move_between(before, obs)
    return moves


def contact_moves(body: str, mazes_: list, sims: int, macros: int) -> np.ndarray:
    """Random macros (55% forward, 20% each turn, 5% wait; with arcs 35% forward, 15% each turn, 5% wait, 15%
    each arc) from random free cells of ``mazes_`` (training-stream
    mazes, never the held-out sets): rows of (previous macro, macro, the macro before collided, forward, lateral,
    yaw) for every macro."""
    rng = np.random.default_rng(0)
    rows = []
    count = len(world_macros())
    share = [0.35, 0.15, 0.15, 0.05, 0.15, 0.15] if WORLD.get("arcs") else [0.55, 0.2, 0.2, 0.05]
    for k, maze in enumerate(mazes_):
        sim = ge.BatchedSimulator(maze, num_envs=sims, seed=k, body=body, time_limit=macros + 1,
                                  reset=ge.ResetDistribution(mode="band", probability=1.0), **WORLD)
        obs = sim.reset()
        previous, touching = np.full(sims, int(Macro.WAIT)), np.zeros(sims, dtype=bool)
        for _ in range(macros):
            actions = rng.choice(count, size=sims, p=share)
            before, obs = obs, sim.step(actions)
            rows.append(np.column_stack([previous, actions, touching, move_between(before, obs)]))
            previous, touching = actions, obs["collision"][:, 0].copy()
    return np.concatenate(rows)


BEARINGS = np.deg2rad(np.arange(0, 360, 15))


def reach(model, data, geoms: list[int], torso: int) -> np.ndarray:
    """(bearings,) how far the ``geoms`` (spheres, capsules, cylinders, ellipsoids, boxes; each with its contact
    margin) reach from the torso's centre along each bearing of :data:`BEARINGS` in the torso's frame, now: the
    largest of their support functions."""
    rotation = data.xmat[torso].reshape(3, 3)
    directions = np.stack([np.cos(BEARINGS), np.sin(BEARINGS), np.zeros(len(BEARINGS))], axis=1) @ rotation.T
    best = np.zeros(len(BEARINGS))
    for g in geoms:
        kind, size = int(model.geom_type[g]), model.geom_size[g]
        local = directions @ data.geom_xmat[g].reshape(3, 3)  # the bearings in the geom's frame
        if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            extent = np.full(len(BEARINGS), size[0])
        elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            extent = np.abs(local[:, 2]) * size[1] + size[0]
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            extent = np.abs(local[:, 2]) * size[1] + np.hypot(local[:, 0], local[:, 1]) * size[0]
        elif kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            extent = np.linalg.norm(local * size, axis=1)
        elif kind == mujoco.mjtGeom.mjGEOM_BOX:
            extent = np.abs(local) @ size
        else:
            raise ValueError(f"geom {g}: no reach for geom type {kind}")
        centre = (data.geom_xpos[g] - data.xpos[torso]) @ directions.T
        best = np.maximum(best, centre + extent + model.geom_margin[g])
    return best


def footprint(body: str, macros: int = 300, seed: int = 0) -> np.ndarray:
    """(bearings,) the body's reach per bearing, the farthest over each random macro, averaged over ``macros``
    of them on the open floor (the dm_control task, so every physics step is seen)."""
    env = ge.load(open_floor(), seed=seed, body=body, **WORLD)
    env.reset()
    model, data = env.physics.model.ptr, env.physics.data.ptr
    geoms = [g for g in range(model.ngeom) if model.geom_group[g] == ROBOT_GEOM_GROUP
             and (model.geom_contype[g] or model.geom_conaffinity[g])]
    torso = model.body(env.task.world.robot.root_body.full_identifier).id
    seen: list[np.ndarray] = []
    after_substep = env.task.after_substep

    def record(physics, random_state):
        seen.append(reach(model, data, geoms, torso))
        after_substep(physics, random_state)

    env.task.after_substep = record
    rng = np.random.default_rng(seed)
    per_macro = []
    for _ in range(macros):
        seen.clear()
        if env.step(np.array(rng.integers(len(world_macros())))).last():
            env.reset()
        per_macro.append(np.max(seen, axis=0))
    return np.mean(per_macro, axis=0)


def grouped_stats(previous: np.ndarray, actions: np.ndarray, moves: np.ndarray) -> tuple[np.ndarray, ...]:
    """Mean, std and count of ``moves`` (..., 3) per (previous macro, macro), both arrays shaped like its leading
    axes."""
    m = len(world_macros())
    mean, std, count = np.zeros((m, m, 3)), np.zeros((m, m, 3)), np.zeros((m, m), dtype=int)
    for p in range(m):
        for a in range(m):
            sel = moves[(previous == p) & (actions == a)]
            count[p, a] = len(sel)
            if len(sel):
                mean[p, a], std[p, a] = sel.mean(axis=0), sel.std(axis=0)
    return mean, std, count


def contact_stats(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, std and count per (previous, macro) of the macros that start in contact (the macro before collided)."""
    touching = rows[rows[:, 2] == 1]
    return grouped_stats(touching[:, 0], touching[:, 1], touching[:, 3:])


def pair_stats(actions: np.ndarray, moves: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, std and count of each (previous, macro) pair; the first macro's previous is WAIT (the settle)."""
    previous = np.concatenate([np.full((len(actions), 1), int(Macro.WAIT)), actions[:, :-1]], axis=1)
    return grouped_stats(previous, actions, moves)


def report(name: str, value: float, unit: str, ok: bool | None, target: str = "") -> None:
    verdict = "" if ok is None else ("PASS" if ok else "FAIL")
    if ok is not None:
        RESULTS.append(bool(ok))
    print(f"  {name:<58s} {value:>9.4f} {unit:<6s} {target:<16s} {verdict}")


def literal(name: str, array: np.ndarray) -> str:
    """``array`` (M, M, 3) as Python source, two (previous, macro) cells a line."""
    def cells(row):
        return ", ".join("[" + ", ".join(f"{v:.5f}" for v in cell) + "]" for cell in row)

    rows = ",\n".join("    [" + ",\n     ".join(cells(row[k:k + 2]) for k in range(0, len(row), 2)) + "]"
                      for row in array)
    return f"{name} = np.array([\n{rows},\n])"


def follower_steps(body: str, layout: str, episodes: int, **options) -> tuple[float, float, float]:
    """The A* route follower from the fixed start, ``episodes`` seeds at once: median steps of the episodes that
    reached the goal, success rate, collisions per episode."""
    sim = ge.BatchedSimulator(layout, num_envs=episodes, seed=0, body=body, **options, **WORLD)
    follower = ge.RouteFollower(sim.layout)
    obs = sim.reset()
    done = np.zeros(episodes, dtype=bool)
    steps = np.full(episodes, np.nan)
    collisions = np.zeros(episodes)
    reached = np.zeros(episodes, dtype=bool)
    for t in range(sim.events_cfg.time_limit):
        heading = yaw_of(obs)
        obs = sim.step(follower(obs["gps"], heading))
        collisions += obs["collision"][:, 0] & ~done
        new = (obs["terminated"][:, 0] | obs["truncated"][:, 0]) & ~done
        reached |= new & obs["reached_goal"][:, 0]
        steps[new & obs["reached_goal"][:, 0]] = t + 1
        done |= new
        if done.all():
            break
    return float(np.nanmedian(steps)) if reached.any() else float("nan"), reached.mean(), collisions.mean()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fit", action="store_true", help="print the fitted motion model to paste")
    parser.add_argument("--arcs", action="store_true", help="the world with arcs: its 6-macro model (_ARC_*)")
    parser.add_argument("--sims", type=int, default=256)
    parser.add_argument("--macros", type=int, default=60)
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--maze-sims", type=int, default=64, help="robots per training maze of the contact protocol")
    parser.add_argument("--heldout", type=int, default=12, help="also the follower on this many mazes of each "
                        "held-out set (4 seeds each; informative, no target)")
    args = parser.parse_args(argv)
    WORLD.update({"arcs": True} if args.arcs else {})
    names = ("_ARC_MEAN", "_ARC_STD", "_ARC_CONTACT_MEAN", "_ARC_CONTACT_STD") if args.arcs else (
        "_MEAN", "_STD", "_CONTACT_MEAN", "_CONTACT_STD")

    print("footprint: reach [m] per bearing in the dog's frame, the farthest over a macro, mean of 300 random macros")
    q_reach, f_reach = footprint("quadruped"), footprint("fast")
    print("  bearing [deg] " + " ".join(f"{b:5.0f}" for b in np.rad2deg(BEARINGS)))
    print("  quadruped     " + " ".join(f"{r:5.3f}" for r in q_reach))
    print("  fast          " + " ".join(f"{r:5.3f}" for r in f_reach))
    gap = np.abs(f_reach - q_reach).max()
    report("footprint |fast - quadruped|, worst bearing", gap * 100, "cm", gap <= 0.02, "<= 2 cm")
    rng = np.random.default_rng(0)
    actions = rng.integers(0, len(world_macros()), size=(args.sims, args.macros))
    t0 = time.perf_counter()
    quad = macro_moves("quadruped", actions)
    print(f"quadruped: {args.sims} x {args.macros} random macros on an open floor ({time.perf_counter() - t0:.0f} s)")
    q_mean, q_std, count = pair_stats(actions, quad)
    if args.fit:
        print("# python benchmarks/fast_body.py --fit " + "--arcs " * args.arcs
              + f"--sims {args.sims} --macros {args.macros}")
        print(literal(names[0], q_mean))
        print(literal(names[1], q_std))
    if args.fit:
        import guidedog.envs.fast_body as fast_body
        from guidedog.envs import mazes

        getattr(fast_body, names[0])[...] = q_mean  # this process's fast body: the new fit
        getattr(fast_body, names[1])[...] = q_std
    fast = macro_moves("fast", actions)
    f_mean, f_std, _ = pair_stats(actions, fast)

    print("\nper (previous, macro): mean forward [m] and yaw [deg], quadruped -> fast (target: within 5%)")
    for p in world_macros():
        for a in world_macros():
            for axis, unit, floor, scale in ((0, "m", 0.01, 1.0), (2, "deg", np.radians(1), 180 / np.pi)):
                q, f = q_mean[p, a, axis], f_mean[p, a, axis]
                if abs(q) >= floor:
                    ratio = f / q
                    report(f"{p.name}->{a.name} {'forward' if axis == 0 else 'yaw'} fast/quadruped", ratio, "",
                           abs(ratio - 1) <= 0.05, "0.95-1.05")
                else:
                    tol = 0.005 if axis == 0 else np.radians(0.5)
                    report(f"{p.name}->{a.name} {'forward' if axis == 0 else 'yaw'} |fast - quadruped|",
                           abs(f - q) * scale, unit, abs(f - q) <= tol, f"<= {tol * scale:.3g} {unit}")
    print("\nspread (std) of forward / lateral / yaw per macro, mean over pairs, quadruped -> fast:")
    for axis, name in enumerate(("forward", "lateral", "yaw")):
        print(f"  {name:<8s} {q_std[..., axis].mean():.5f} -> {f_std[..., axis].mean():.5f}")
    print(f"  samples per pair: {count.min()}-{count.max()}")

    from guidedog.envs import mazes

    train = [mazes.generate(seed) for seed in range(6)]  # the training stream's generator, never a held-out set
    q_rows = contact_moves("quadruped", train, args.maze_sims, 80)
    q_contact, q_contact_std, _ = contact_stats(q_rows)
    if args.fit:
        contact_mean, contact_std = getattr(fast_body, names[2]), getattr(fast_body, names[3])
        contact_mean[...], contact_std[...] = q_contact, q_contact_std
        realised, _, _ = contact_stats(contact_moves("fast", train, args.maze_sims, 80))
        contact_mean[...] = q_contact + (q_contact - realised)
        print(literal(names[2], contact_mean))
        print(literal(names[3], q_contact_std))
    f_rows = contact_moves("fast", train, args.maze_sims, 80)
    print("\nrandom macros from random cells of 6 training mazes: share of macros that collide, quadruped -> fast: "
          f"{q_rows[:, 2].mean():.3f} -> {f_rows[:, 2].mean():.3f}")
    print("macros that start in contact, mean forward / lateral [m] / yaw [rad], quadruped -> fast:")
    for a in world_macros():
        q = q_rows[(q_rows[:, 2] == 1) & (q_rows[:, 1] == a), 3:].mean(axis=0)
        f = f_rows[(f_rows[:, 2] == 1) & (f_rows[:, 1] == a), 3:].mean(axis=0)
        print(f"  {a.name:<10s} " + "  ".join(f"{x:+.4f} -> {y:+.4f}" for x, y in zip(q, f)))

    print("\nscripted A* follower from the fixed start (target: median steps within 10%)")
    for layout, options in (("simple", {}), ("dynamic", {}), ("dynamic", {"pedestrian_avoidance": "sidestep"})):
        q_steps, q_success, q_coll = follower_steps("quadruped", layout, args.episodes, **options)
        f_steps, f_success, f_coll = follower_steps("fast", layout, args.episodes, **options)
        name = layout + (" (sidestep)" if options else "")
        print(f"  {name}: quadruped {q_steps:.0f} steps, success {q_success:.0%}, {q_coll:.1f} collisions/ep; "
              f"fast {f_steps:.0f} steps, success {f_success:.0%}, {f_coll:.1f} collisions/ep")
        report(f"{name} follower median steps fast/quadruped", f_steps / q_steps, "",
               abs(f_steps / q_steps - 1) <= 0.10 if not options else None, "0.90-1.10" if not options else "")
    if args.heldout:
        from guidedog.envs import mazes

        print(f"\nscripted A* follower on the first {args.heldout} mazes of each held-out set, 4 seeds each "
              "(pedestrians: sidestep), per body: median over mazes of the median steps, success, collisions/ep")
        for name in ("heldout_static", "heldout_dynamic"):
            rows = {body: [follower_steps(body, maze, 4, pedestrian_avoidance="sidestep")
                           for maze in mazes.heldout(name)[:args.heldout]] for body in ("quadruped", "fast")}
            q, f = np.array(rows["quadruped"]), np.array(rows["fast"])
            both = np.isfinite(q[:, 0]) & np.isfinite(f[:, 0])
            ratio = np.median(f[both, 0] / q[both, 0]) if both.any() else float("nan")
            print(f"  {name}: quadruped {np.nanmedian(q[:, 0]):.0f} steps, success {q[:, 1].mean():.0%}, "
                  f"{q[:, 2].mean():.1f} collisions/ep; fast {np.nanmedian(f[:, 0]):.0f} steps, success "
                  f"{f[:, 1].mean():.0%}, {f[:, 2].mean():.1f} collisions/ep; median per-maze steps ratio "
                  f"fast/quadruped {ratio:.2f}")
    print(f"\n{sum(RESULTS)}/{len(RESULTS)} PASS")
    return 0 if all(RESULTS) else 1


if __name__ == "__main__":
    sys.exit(main())
