"""Calibrate and benchmark the scaled quadruped's macro-actions (real physics, default GaitConfig).

Prints each figure against its target with PASS/FAIL and exits non-zero if any fails. Everything runs in
the calibration scene (composer base Arena + floor [+ wall]); many sims are stepped together in C with
``mujoco.batch.Batch``, one ``rollout`` call per macro (the control table), no Python per physics step.

    .venv/bin/python benchmarks/gait.py [--nthread 2] [--sequences 200] [--macros 100] [--arcs]

``--arcs``: the gait with ARC_LEFT / ARC_RIGHT (``GaitConfig(arcs=True)``): their turn and forward distance per
macro too, and the random sequences draw from all 6 macros.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # dm_control probes a GL backend on import

import mujoco  # noqa: E402
import mujoco.batch  # noqa: E402
import numpy as np  # noqa: E402

from guidedog.envs.gait import GaitConfig, Macro, calibration_scene, control_tables  # noqa: E402
from guidedog.envs.robot import LEGS  # noqa: E402

SETTLE_S = 0.5  # standing still after the spawn drop, before any macro
RESULTS: list[bool] = []


def report(name: str, value: float, unit: str, ok: bool | None, target: str = "") -> None:
    """One line per figure; ``ok=None`` marks an informational figure."""
    verdict = "" if ok is None else ("PASS" if ok else "FAIL")
    if ok is not None:
        RESULTS.append(bool(ok))
    print(f"  {name:<50s} {value:>9.3f} {unit:<8s} {target:<14s} {verdict}")


def compile_scene(cfg: GaitConfig, wall_distance: float | None = None):
    root, robot = calibration_scene(cfg, wall_distance)
    model = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
    assert model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE  # the robot's free joint: qpos[0:7]
    return model, robot


def yaw_of(quat: np.ndarray) -> np.ndarray:
    w, x, y, z = np.moveaxis(quat, -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def upright_of(quat: np.ndarray) -> np.ndarray:
    """z of the torso's up axis (1 upright, <0.5 fallen); NaN counts as fallen."""
    up = 1 - 2 * (quat[..., 1] ** 2 + quat[..., 2] ** 2)
    return np.where(np.isfinite(up), up, -1.0)


class BatchRunner:
    """``nsim`` robots that start standing at the origin facing +x; ``run(actions)`` plays macro columns."""

    def __init__(self, cfg: GaitConfig, nsim: int, nthread: int):
        self.cfg = cfg
        self.model, self.robot = compile_scene(cfg)
        self.tables = control_tables(cfg)
        self.batch = mujoco.batch.Batch(self.model, nsim, nthread)
        self.batch.qpos[:, 2] = self.robot.standing_height
        self.batch.ctrl[:] = self.tables[Macro.WAIT, 0]
        self.batch.step(nstep=int(round(SETTLE_S / cfg.timestep)))
        self.steps = 0

    def run(self, actions: np.ndarray):
        """actions (nsim, k) -> poses at macro boundaries (nsim, k+1, 7), min upright and NaN flag per sim."""
        nsim, k = actions.shape
        poses = [self.batch.qpos[:, :7].copy()]
        min_up = np.ones(nsim)
        for j in range(k):
            rec = self.batch.rollout(self.cfg.steps_per_macro, self.tables[actions[:, j]], record=("qpos",))
            min_up = np.minimum(min_up, upright_of(rec["qpos"][..., 3:7]).min(axis=1))
            poses.append(rec["qpos"][:, -1, :7].copy())
        self.steps += nsim * k * self.cfg.steps_per_macro
        bad = self.batch.warning[:, mujoco.mjtWarning.mjWARN_BADQACC, 0] > 0
        return np.stack(poses, axis=1), min_up, bad


def macro_effects(poses: np.ndarray):
    """Per-macro displacement in the robot's frame at the macro's start (forward, left; m) and yaw (deg)."""
    yaw = yaw_of(poses[..., 3:7])
    d = np.diff(poses[..., :2], axis=1)
    c, s = np.cos(yaw[:, :-1]), np.sin(yaw[:, :-1])
    fwd = c * d[..., 0] + s * d[..., 1]
    left = -s * d[..., 0] + c * d[..., 1]
    dyaw = np.degrees(np.angle(np.exp(1j * np.diff(yaw, axis=1))))
    return fwd, left, dyaw


def steady(cfg, macro, nthread, nsim=32, prefix=5, k=12, warmup=2, seed=0):
    """Repeat one macro after a random prefix (so the start state varies); stats after ``warmup`` macros."""
    rng = np.random.default_rng(seed)
    acts = np.concatenate([rng.integers(0, cfg.num_macros, (nsim, prefix)), np.full((nsim, k), int(macro))], 1)
    runner = BatchRunner(cfg, nsim, nthread)
    poses, min_up, _ = runner.run(acts)
    return macro_effects(poses[:, prefix + warmup :]), min_up


def toe_diagonal(cfg) -> tuple[float, float]:
    """Toe-to-toe diagonal (outer edges of the toe spheres, m): standing (settled) and the max in the gait."""
    model, robot = compile_scene(cfg)
    data = mujoco.MjData(model)
    data.qpos[2] = robot.standing_height
    tables = control_tables(cfg)
    data.ctrl[:] = tables[Macro.WAIT, 0]
    mujoco.mj_step(model, data, int(round(SETTLE_S / cfg.timestep)))
    toes = [model.geom(robot.mjcf_model.find("geom", f"toe_{leg}").full_identifier).id for leg in LEGS]
    radius = model.geom_size[toes[0], 0]

    def diag():
        p = data.geom_xpos[toes, :2]
        return max(np.linalg.norm(p[0] - p[2]), np.linalg.norm(p[1] - p[3])) + 2 * radius

    standing, widest = diag(), 0.0
    for macro in [m for m in cfg.macros if m != Macro.WAIT] * 3:
        for row in tables[macro]:
            data.ctrl[:] = row
            mujoco.mj_step(model, data)
            widest = max(widest, diag())
    return standing, widest


def wall_test(cfg, wall_distance=0.6, duration=5.0):
    """Walk FORWARD into a wall (near face at x = wall_distance) for ``duration`` s."""
    model, robot = compile_scene(cfg, wall_distance)
    data = mujoco.MjData(model)
    data.qpos[2] = robot.standing_height
    tables = control_tables(cfg)
    data.ctrl[:] = tables[Macro.WAIT, 0]
    mujoco.mj_step(model, data, int(round(SETTLE_S / cfg.timestep)))
    wall = model.geom("wall").id
    robot_geoms = {model.geom(g.full_identifier).id for g in robot.body_geoms}
    min_up, first_contact, wall_contacts = 1.0, None, set()
    for _ in range(int(round(duration / cfg.macro_duration))):
        for row in tables[Macro.FORWARD]:
            data.ctrl[:] = row
            mujoco.mj_step(model, data)
            min_up = min(min_up, float(upright_of(data.qpos[3:7])))
            for con in data.contact[: data.ncon]:
                pair = {con.geom1, con.geom2}
                if wall in pair and pair & robot_geoms:
                    wall_contacts |= pair - {wall}
                    if first_contact is None:
                        first_contact = data.time - SETTLE_S
    mujoco.mj_forward(model, data)
    gap = min(mujoco.mj_geomDistance(model, data, wall, g, 1.0, None) for g in robot_geoms)
    names = sorted(model.geom(g).name.split("/")[-1] for g in wall_contacts)
    return dict(
        min_up=min_up,
        torso_to_wall=wall_distance - float(data.qpos[0]),
        gap=gap,
        first_contact=first_contact,
        contact_geoms=names,
        finite=bool(np.all(np.isfinite(data.qpos))),
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nthread", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--sequences", type=int, default=200)
    parser.add_argument("--macros", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--arcs", action="store_true", help="the 6-macro gait (ARC_LEFT, ARC_RIGHT)")
    args = parser.parse_args(argv)
    cfg = GaitConfig(arcs=args.arcs)
    t_start = time.perf_counter()
    print(f"gait benchmark: {cfg}")
    print(f"  {cfg.steps_per_macro} steps/macro, {args.nthread} threads, mujoco {mujoco.__version__}")

    print("robot")
    model, robot = compile_scene(cfg)
    hinge = model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE
    armature = float(model.dof_armature[model.jnt_dofadr[hinge]].max())
    print(f"  armature factor {robot.armature_factor:g}: joint armature {armature:.3g} kg m^2")
    mass = float(model.body_subtreemass[model.body(robot.root_body.full_identifier).id])
    report("mass", mass, "kg", 1.0 <= mass <= 3.0, "[1, 3]")
    standing, widest = toe_diagonal(cfg)
    report("toe-to-toe diagonal, standing", standing, "m", standing <= 0.5, "<= 0.5")
    report("toe-to-toe diagonal, widest while walking", widest, "m", widest <= 0.5, "<= 0.5")

    T = cfg.macro_duration
    print("forward (32 sims, random 5-macro prefix, 12 FORWARD, first 2 skipped)")
    (fwd, left, dyaw), min_up = steady(cfg, Macro.FORWARD, args.nthread)
    speed = fwd.mean() / T
    report("forward speed", speed, "m/s", speed >= 0.2, ">= 0.2")
    report("  distance per macro", fwd.mean() * 100, "cm", None)
    report("  sideways drift per macro", left.mean() * 100, "cm", None)
    report("  heading drift per macro (mean |per-sim mean|)", np.abs(dyaw.mean(1)).mean(), "deg", None)
    report("  max tilt", math.degrees(math.acos(min(1.0, min_up.min()))), "deg", None)

    for macro, sign in ((Macro.TURN_LEFT, 1), (Macro.TURN_RIGHT, -1)):
        print(f"{macro.name} (32 sims, random 5-macro prefix, 12 {macro.name}, first 2 skipped)")
        (fwd, left, dyaw), min_up = steady(cfg, macro, args.nthread, seed=1)
        rate = dyaw.mean() / T
        drift = np.hypot(fwd, left).mean() * 100
        report(
            "turn rate (+ = counter-clockwise)",
            rate,
            "deg/s",
            sign * rate >= 45,
            f"{'+' if sign > 0 else '-'}>= 45",
        )
        report("  turn per macro", dyaw.mean(), "deg", None)
        report("  translational drift per macro", drift, "cm", drift < 2.0, "< 2")
        report("  max tilt", math.degrees(math.acos(min(1.0, min_up.min()))), "deg", None)

    for macro, sign in ((Macro.ARC_LEFT, 1), (Macro.ARC_RIGHT, -1))[:2 * cfg.arcs]:
        print(f"{macro.name} (32 sims, random 5-macro prefix, 12 {macro.name}, first 2 skipped)")
        (fwd, left, dyaw), min_up = steady(cfg, macro, args.nthread, seed=3)
        turn = sign * dyaw.mean()
        report("turn per macro (toward its side)", turn, "deg", 8 <= turn <= 16, "[8, 16]")
        report("  forward per macro", fwd.mean() * 100, "cm", fwd.mean() >= 0.05, ">= 5")
        report("  sideways per macro (+ = left)", left.mean() * 100, "cm", None)
        report("  max tilt", math.degrees(math.acos(min(1.0, min_up.min()))), "deg", None)

    print("WAIT (32 sims: random 5-macro prefix, 5 FORWARD, 3 WAIT to stop, then 10 WAIT measured)")
    nsim = 32
    rng = np.random.default_rng(2)
    stop_walk = [[Macro.FORWARD] * 5 + [Macro.WAIT] * 13] * nsim
    acts = np.concatenate([rng.integers(0, cfg.num_macros, (nsim, 5)), stop_walk], 1)
    runner = BatchRunner(cfg, nsim, args.nthread)
    poses, _, _ = runner.run(acts)
    stop = np.linalg.norm(poses[:, 13, :2] - poses[:, 10, :2], axis=1).mean() * 100
    drifts = np.linalg.norm(poses[:, 23, :2] - poses[:, 13, :2], axis=1) * 100 / (10 * T)
    report("  stopping distance after FORWARD (3 WAITs)", stop, "cm", None)
    report("wait drift (mean over sims)", drifts.mean(), "cm/s", drifts.mean() < 1.0, "< 1")
    report("  wait drift, worst sim", drifts.max(), "cm/s", None)

    print(f"falls ({args.sequences} sequences x {args.macros} uniformly random macros)")
    t0 = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    runner = BatchRunner(cfg, args.sequences, args.nthread)
    acts = rng.integers(0, cfg.num_macros, (args.sequences, args.macros))
    poses, min_up, bad = runner.run(acts)
    elapsed = time.perf_counter() - t0
    fallen = (min_up < 0.5) | bad | ~np.all(np.isfinite(poses), axis=(1, 2))
    report("falls (upright < 0.5 or NaN)", int(fallen.sum()), "", int(fallen.sum()) == 0, "== 0")
    report("  max tilt over all sequences", math.degrees(math.acos(min(1.0, min_up.min()))), "deg", None)
    fwd, left, dyaw = macro_effects(poses)
    for macro in cfg.macros:
        sel = acts == macro
        print(
            f"    {macro.name:<10s} in random sequences: forward {fwd[sel].mean() * 100:6.2f} +- "
            f"{fwd[sel].std() * 100:4.2f} cm, left {left[sel].mean() * 100:5.2f} +- "
            f"{left[sel].std() * 100:4.2f} cm,"
            f" yaw {dyaw[sel].mean():6.2f} +- {dyaw[sel].std():5.2f} deg"
        )
    report("  physics steps/s (batched)", runner.steps / elapsed, "", None)
    report("  macros/s (batched)", args.sequences * args.macros / elapsed, "", None)

    print("wall (FORWARD into a wall 0.6 m ahead for 5 s)")
    w = wall_test(cfg)
    flipped = w["min_up"] < 0.5 or not w["finite"]
    report("flipped (0 = no)", float(flipped), "", not flipped, "== 0")
    report("  max tilt", math.degrees(math.acos(min(1.0, w["min_up"]))), "deg", None)
    report("  final torso-centre distance to the wall", w["torso_to_wall"] * 100, "cm", None)
    report("  final gap, closest robot geom to wall (<0: pen.)", w["gap"] * 100, "cm", None)
    if w["first_contact"] is None:
        print("    the robot never touched the wall")
    else:
        touching = ", ".join(w["contact_geoms"])
        print(
            f"    first wall contact after {w['first_contact']:.2f} s of walking; "
            f"robot geoms that touched it: {touching}"
        )

    total = time.perf_counter() - t_start
    print(f"benchmark time {total:.1f} s; {sum(RESULTS)}/{len(RESULTS)} targets PASS")
    return 0 if all(RESULTS) else 1


if __name__ == "__main__":
    sys.exit(main())
