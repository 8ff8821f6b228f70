"""Pictures of a policy on mazes it never saw (issue 15): its greedy paths on a dozen held-out mazes, and its
held-out success against training frames from the snapshots a run kept (``snapshots=true``).

    python benchmarks/heldout_figures.py RUN [--set heldout_dynamic] [--mazes 12] [--body quadruped]
        [--curve --curve-mazes 100 --curve-body fast] [--out DIR]

``--mazes``: the first N mazes of the set, one greedy episode each from its own start to its own goal (env seed
20000 + k, as ``guidedog eval`` plays them), drawn in a grid: ``<out>/heldout_trajectories.png``. ``--curve``:
every ``checkpoints/frames_<N>.pt`` and ``last.pt`` scored with ``guidedog eval``'s function on ``--curve-mazes``
mazes of the set (success and collision-free success, printed and drawn against frames; an evaluation already
written is read back): ``<out>/heldout_curve.png``. ``--out`` defaults to ``RUN/figures``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from guidedog.envs import mazes  # noqa: E402
from guidedog.envs.draw import draw_layout  # noqa: E402
from guidedog.training.checkpoint import snapshots  # noqa: E402
from guidedog.training.evaluation import evaluate_set, load_run, written_evaluation  # noqa: E402
from guidedog.training.media import greedy_episode, outcome  # noqa: E402


def trajectories(run: Path, set_name: str, count: int, body: str, out: Path) -> Path:
    """A grid of the run's final policy's greedy paths on the first ``count`` mazes of ``set_name``."""
    cols = min(count, 4)
    rows = math.ceil(count / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.6 * rows), squeeze=False)
    reached = clean = 0
    for k, maze in enumerate(mazes.heldout(set_name)[:count]):
        loaded = load_run(run, "last", maze, 20_000 + k, 1, body)
        try:
            xy, _, events = greedy_episode(loaded.env, loaded.parts.greedy, loaded.cfg.time_limit, render=False)
        finally:
            loaded.env.close()
        reached += events["reached_goal"]
        clean += events["reached_goal"] and events["collisions"] == 0
        ax = axes[k // cols][k % cols]
        draw_layout(maze, ax=ax, route=True, trajectories=[xy],
                    title=f"{maze.name}: {outcome(events)}, {len(xy) - 1} steps, {events['collisions']} coll.")
        ax.title.set_fontsize(8)
        ax.set_xlabel("")
        ax.set_ylabel("")
        if ax.get_legend() is not None:
            ax.get_legend().remove()
    for k in range(count, rows * cols):
        axes[k // cols][k % cols].axis("off")
    fig.suptitle(f"{run.name}, final policy on {body}: {reached}/{count} reached, {clean} without a collision")
    fig.tight_layout()
    path = out / "heldout_trajectories.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"{path}: {reached}/{count} reached the goal, {clean} without a collision")
    return path


def curve(run: Path, set_name: str, count: int, body: str, out: Path) -> Path:
    """Held-out success and collision-free success of every snapshot and of last.pt, against frames."""
    names = [p.stem for _, p in snapshots(run)]
    if not names:
        raise SystemExit(f"error: {run} kept no snapshots (train it with snapshots=true)")
    points = []
    for name in [*names, "last"]:
        r = written_evaluation(run, set_name, name, body, count) or evaluate_set(run, set_name, name, count, body=body)
        points.append((r["frames"], r["success_rate"], r["collision_free_success_rate"], r["collisions"]))
        print(f"{name:>16} {r['frames']:>9} frames: success {r['success_rate']:.0%}, "
              f"collision-free {r['collision_free_success_rate']:.0%}, {r['collisions']:.1f} collisions/ep",
              flush=True)
    points = sorted({p[0]: p for p in points}.values())  # the last snapshot and last.pt share their frames
    fig, ax = plt.subplots(figsize=(6, 3.6))
    frames = [p[0] / 1e6 for p in points]
    ax.plot(frames, [100 * p[1] for p in points], "o-", label="success")
    ax.plot(frames, [100 * p[2] for p in points], "s-", label="collision-free success")
    ax.set_xlabel("training frames (millions)")
    ax.set_ylabel(f"% of {count} {set_name} mazes")
    ax.set_ylim(0, 102)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title(f"{run.name} on {body}, snapshots of one run")
    fig.tight_layout()
    path = out / "heldout_curve.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path)
    parser.add_argument("--set", default="heldout_dynamic", choices=mazes.HELDOUT_SETS)
    parser.add_argument("--mazes", type=int, default=12, help="mazes in the trajectory grid (0: no grid)")
    parser.add_argument("--body", default="quadruped", choices=("quadruped", "fast"))
    parser.add_argument("--curve", action="store_true", help="also the held-out curve from the run's snapshots")
    parser.add_argument("--curve-mazes", type=int, default=100)
    parser.add_argument("--curve-body", default="fast", choices=("quadruped", "fast"))
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    out = args.out or args.run / "figures"
    out.mkdir(parents=True, exist_ok=True)
    if args.mazes > 0:
        trajectories(args.run, args.set, args.mazes, args.body, out)
    if args.curve:
        print(curve(args.run, args.set, args.curve_mazes, args.curve_body, out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
