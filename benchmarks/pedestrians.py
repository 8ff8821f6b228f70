"""Pedestrians that give way: "sidestep" against "stop" in a straight 1 m (2-cell) corridor, in the dm_control world.

The corridor runs along x; a pedestrian walks back and forth along the robot's lane (the lower row of cells, as
a route on cell centres does), at a speed (0.5-1.2 m/s) and starting point drawn from the seed. The robot keeps
to that lane, the middle of the 0.55 m a pedestrian that steps aside leaves free (y = -0.225 m, 0.275 m off
the lower wall). Figures, per mode, over seeds:

- free width: at the closest approach (centre to centre) between the pedestrian and a robot standing still
  in its lane, or one walking along it towards the goal at 0.275 m/s, the free width between the
  pedestrian's body and the wall on the robot's side (the lower wall; when the pedestrian has stepped aside,
  the far wall from it). Target (issue 14): >= 0.5 m.
- passes: a follower keeping to its lane walks from the start to the goal (8.5 m) with zero
  collisions (walls or pedestrian) within 200 macros. Target: >= 95 of 100 seeds with "sidestep".
- falls (the built-in ``dynamic`` maze, random macros from random route starts): walking 70 kg pedestrians
  must not knock the robot over, and no pedestrian comes within its radius of a wall.
- generated mazes (the first ``--mazes`` of ``heldout_dynamic``): the scripted A* route follower
  (``RouteFollower``, on corridor centre lines, no avoidance of its own): goals, collisions, falls.
- the controller's cost per macro for 256 worlds of ``dynamic`` (5 pedestrians each), a robot 0.8 m from one.

    .venv/bin/python benchmarks/pedestrians.py [--seeds 100] [--contrast-seeds 20] [--fall-episodes 24] [--mazes 12]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # dm_control probes a GL backend on import

import numpy as np  # noqa: E402

import guidedog.envs as ge  # noqa: E402
from guidedog.envs import BASIC_MACROS, Layout, Macro, mazes  # noqa: E402
from guidedog.envs.pedestrians import PEDESTRIAN_RADIUS, CrowdConfig, PedestrianRoutes  # noqa: E402

CORRIDOR_TEXT = """
####################
#..................#
#S................G#
####################
pedestrian 0.5-1.2: 2,17 2,2
"""
CORRIDOR = Layout.from_text(CORRIDOR_TEXT, shape=(4, 20), name="corridor")
WALL_LOW, WALL_HIGH = -0.5, 0.5  # the corridor's walls (y, metres): rows 1 and 2 are free
LANE = -0.225  # the robot's lane: keeps right walking +x, in the middle of the 0.55 m a sidestep leaves
TIME_LIMIT = 200  # macros; the follower needs about 105 to walk the corridor
STAND_MACROS = 80  # a standing robot waits this long: every pedestrian reaches it at least once
RESULTS: list[bool] = []


def lane_macro(gps: np.ndarray, heading: np.ndarray, lane: float = LANE, lookahead: float = 0.3,
               threshold: float = np.radians(10)) -> int:
    """Walk +x along the line y = ``lane``: turn when the bearing to a point ``lookahead`` ahead on it is off by
    more than ``threshold``."""
    yaw = np.arctan2(heading[1], heading[0])
    err = np.angle(np.exp(1j * (np.arctan2(lane - gps[1], lookahead) - yaw)))
    return int(Macro.TURN_LEFT if err > threshold else Macro.TURN_RIGHT if err < -threshold else Macro.FORWARD)


def free_width(ped_y: float) -> float:
    """Free width (m) between the pedestrian's body and the wall on the robot's side (the lower wall)."""
    return float(ped_y - PEDESTRIAN_RADIUS - WALL_LOW)


def corridor_episode(seed: int, mode: str, stand: bool = False) -> dict:
    """One episode in the corridor: the robot follows its lane to the goal (or, ``stand``, stands in it).

    Returns passed (goal reached with zero collisions), reached, collisions, steps, and at the closest
    approach: its centre distance, the pedestrian's free width on the robot's side (``free_width``) and the
    free width to the far wall from the pedestrian (``far_width``).
    """
    env = ge.load(CORRIDOR, seed=seed, pedestrian_avoidance=mode, time_limit=TIME_LIMIT)
    ts = env.reset()
    idx = env.task._index
    data = env.physics.data.ptr
    if stand:  # in the middle of its lane, or 2 m further from a pedestrian that starts close
        ped_x = data.qpos[idx.ped_qpos[0, 0]]
        x = 0.0 if abs(ped_x) > 1.0 else -2.0 * np.sign(ped_x or 1.0)
        env.task.place_robot(env.physics, (x, LANE), yaw=0.0, settle=True)
        ts = env.step(Macro.WAIT)
    collisions, steps = 0, 0
    closest = (np.inf, np.nan, np.nan)
    while not ts.last() and not (stand and steps >= STAND_MACROS):
        obs = ts.observation
        ts = env.step(Macro.WAIT if stand else lane_macro(obs["gps"], obs["heading"]))
        steps += 1
        collisions += int(ts.observation["collision"][0])
        ped = data.qpos[idx.ped_qpos[0]]
        gap = float(np.linalg.norm(ped - ts.observation["gps"]))
        width = free_width(ped[1])
        far = max(width, WALL_HIGH - ped[1] - PEDESTRIAN_RADIUS)
        if gap < closest[0]:
            closest = (gap, width, far)
    reached = bool(ts.observation["reached_goal"][0])
    return {"passed": reached and collisions == 0, "reached": reached, "collisions": collisions, "steps": steps,
            "closest": closest[0], "free_width": closest[1], "far_width": closest[2],
            "fell": bool(ts.observation["fell"][0])}


def dynamic_falls(mode: str, episodes: int, macros: int = 100) -> dict:
    """Random macros from random A*-route starts in ``dynamic`` (as docs/world.md measures yielding): falls,
    collisions, and the smallest distance from a pedestrian's centre to a wall."""
    layout = ge.Layout.builtin("dynamic")
    route = layout.centred(layout.shortest_path()[:-1])
    falls = collisions = total = 0
    clearance = np.inf
    for ep in range(episodes):
        env = ge.load(layout, seed=ep, pedestrian_avoidance=mode)
        env.reset()
        rng = np.random.RandomState(1000 + ep)
        routes, idx, data = env.task.world.routes, env.task._index, env.physics.data.ptr
        peds = data.qpos[idx.ped_qpos]
        for _ in range(20):  # a start at least 0.8 m from every pedestrian, as the batched env's curriculum
            xy = route[rng.randint(len(route))]
            if np.linalg.norm(peds - xy, axis=-1).min() >= 0.8:
                break
        env.task.place_robot(env.physics, xy, yaw=rng.uniform(-np.pi, np.pi), settle=True)
        for _ in range(macros):
            ts = env.step(rng.randint(BASIC_MACROS))
            total += 1
            collisions += int(ts.observation["collision"][0])
            clearance = min(clearance, float(routes.wall_clearance(data.qpos[idx.ped_qpos]).min()))
            if ts.observation["fell"][0]:
                falls += 1
            if ts.last():
                break
    return {"falls": falls, "macros": total, "collisions": collisions, "wall_clearance": clearance}


def route_follower(layouts, mode: str) -> dict:
    """The A* route follower from the fixed start of each layout (seed = its index): goals, collisions, falls,
    and the smallest distance from a pedestrian's centre to a wall."""
    goals = collisions = falls = 0
    clearance = np.inf
    for i, layout in enumerate(layouts):
        env = ge.load(layout, seed=i, pedestrian_avoidance=mode)
        follower = ge.RouteFollower(layout)
        ts = env.reset()
        routes, idx, data = env.task.world.routes, env.task._index, env.physics.data.ptr
        while not ts.last():
            obs = ts.observation
            yaw = np.arctan2(obs["heading"][1], obs["heading"][0])
            ts = env.step(follower(obs["gps"][None], np.array([yaw]))[0])
            collisions += int(ts.observation["collision"][0])
            clearance = min(clearance, float(routes.wall_clearance(data.qpos[idx.ped_qpos]).min()))
        goals += int(ts.observation["reached_goal"][0])
        falls += int(ts.observation["fell"][0])
    return {"goals": goals, "collisions": collisions, "falls": falls, "wall_clearance": clearance}


def controller_ms(mode: str, worlds: int = 256, calls: int = 20) -> float:
    """Milliseconds per ``PedestrianRoutes.commands`` call (one macro) for ``worlds`` worlds of ``dynamic``."""
    routes = PedestrianRoutes(Layout.builtin("dynamic"))
    positions, targets, speeds = routes.sample(np.random.RandomState(0), worlds)
    robot = positions[:, 1] + 0.8
    crowd = CrowdConfig(pedestrian_avoidance=mode)
    t0 = time.perf_counter()
    for _ in range(calls):
        routes.commands(positions, targets, speeds, 0.3, robot, crowd=crowd)
    return (time.perf_counter() - t0) / calls * 1e3


def report(name: str, value: float, unit: str, ok: bool | None = None, target: str = "") -> None:
    verdict = "" if ok is None else ("PASS" if ok else "FAIL")
    if ok is not None:
        RESULTS.append(bool(ok))
    print(f"  {name:<58s} {value:>8.3f} {unit:<6s} {target:<12s} {verdict}", flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100, help="seeds of the sidestep follower (target 95%%)")
    parser.add_argument("--contrast-seeds", type=int, default=20,
                        help="seeds of the stop follower and of each standing-robot run")
    parser.add_argument("--fall-episodes", type=int, default=24, help="100-macro episodes in dynamic, per mode")
    parser.add_argument("--mazes", type=int, default=12, help="heldout_dynamic mazes for the A* route follower")
    args = parser.parse_args(argv)
    t0 = time.time()
    for mode in ("sidestep", "stop"):
        print(f"{mode}: 1 m corridor, pedestrian 0.5-1.2 m/s along the robot's lane", flush=True)
        n = args.seeds if mode == "sidestep" else args.contrast_seeds
        stand = [corridor_episode(s, mode, stand=True) for s in range(args.contrast_seeds)]
        walk = [corridor_episode(s, mode) for s in range(n)]
        for label, runs in (("standing robot", stand), ("walking robot", walk)):
            width = np.array([r["free_width"] for r in runs])
            sidestep = mode == "sidestep"
            report(f"{label}: free width on its side at closest approach, min", width.min(), "m",
                   width.min() >= 0.5 if sidestep else None, ">= 0.5" if sidestep else "")
            report(f"{label}: ... median", float(np.median(width)), "m")
            report(f"{label}: free width to the far wall, min", min(r["far_width"] for r in runs), "m")
            report(f"{label}: closest approach (centres), min", min(r["closest"] for r in runs), "m")
            report(f"{label}: collisions, total over {len(runs)} seeds", sum(r["collisions"] for r in runs), "")
        passed = sum(r["passed"] for r in walk)
        report(f"follower passes with 0 collisions, of {n} seeds", passed, "",
               passed >= 0.95 * n if mode == "sidestep" else passed == 0,
               ">= 95%" if mode == "sidestep" else "0 (contrast)")
        report("follower steps to the goal, median of passes",
               float(np.median([r["steps"] for r in walk if r["passed"]] or [np.nan])), "macros")
    for mode in ("sidestep", "stop"):
        print(f"{mode}: dynamic, random macros from random route starts", flush=True)
        falls = dynamic_falls(mode, args.fall_episodes)
        report(f"falls in {falls['macros']} macros", falls["falls"], "", falls["falls"] == 0, "0")
        report("collisions", falls["collisions"], "")
        report("pedestrian centre to a wall, min", falls["wall_clearance"], "m",
               falls["wall_clearance"] >= PEDESTRIAN_RADIUS - 0.01, f">= {PEDESTRIAN_RADIUS - 0.01:.2f}")
    layouts = mazes.heldout("heldout_dynamic")[: args.mazes]
    for mode in ("sidestep", "stop"):
        print(f"{mode}: the A* route follower on the first {len(layouts)} heldout_dynamic mazes", flush=True)
        runs = route_follower(layouts, mode)
        report("goals reached", runs["goals"], "")
        report("collisions", runs["collisions"], "")
        report("falls", runs["falls"], "")
        report("pedestrian centre to a wall, min", runs["wall_clearance"], "m",
               runs["wall_clearance"] >= PEDESTRIAN_RADIUS - 0.01, f">= {PEDESTRIAN_RADIUS - 0.01:.2f}")
    print("controller cost, 256 worlds x 5 pedestrians, a robot 0.8 m from one of them", flush=True)
    for mode in ("sidestep", "stop"):
        report(f"{mode}: per macro", controller_ms(mode), "ms")
    print(f"{time.time() - t0:.0f} s; {sum(RESULTS)}/{len(RESULTS)} targets met")
    return 0 if all(RESULTS) else 1


if __name__ == "__main__":
    sys.exit(main())
