"""Top-down pictures of a layout: walls, start, goal, the A* route, pedestrian loops and trajectories.

``python -m guidedog.envs.draw OUT_DIR`` writes ``<name>.png`` (schematic) and ``<name>_render.png`` (a MuJoCo
render from the top-down camera) for every built-in layout.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from guidedog.envs.layout import Layout, builtin_names
from guidedog.envs.oracle import centred_route
from guidedog.envs.task import load


def draw_layout(layout: Layout, ax=None, route: bool = True, pedestrians: bool = True, trajectories=(),
                title: str | None = None, handler_trajectories=(), handler_radius: float = 0.2):
    """Draw ``layout`` on a matplotlib axis (made if not given); ``trajectories``: iterables of (T, 2) xy of the
    dog; ``handler_trajectories``: its handler's (dashed, the handler's body outlined where it ends)."""
    # matplotlib loads on first drawing: the world itself needs no plotting library (and main picks its backend)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    if ax is None:
        _, ax = plt.subplots(figsize=(5, 5))
    w, h = layout.size
    ax.imshow(layout.walls, cmap="Greys", vmin=0, vmax=1.4, extent=(-w / 2, w / 2, -h / 2, h / 2),
              interpolation="nearest")
    if route:
        pts = layout.cell_to_world(np.array(layout.shortest_path()))
        ax.plot(pts[:, 0], pts[:, 1], ":", color="tab:blue", lw=1, label=f"A* route ({len(pts)} cells)")
        c = centred_route(layout)
        ax.plot(c[:, 0], c[:, 1], "-", color="tab:blue", lw=1, alpha=0.35)
    if pedestrians:
        for i, ped in enumerate(layout.pedestrians):
            loop = layout.cell_to_world(np.array(list(ped.waypoints) + [ped.waypoints[0]]))
            ax.plot(loop[:, 0], loop[:, 1], "--", color="tab:orange", lw=1.2,
                    label="pedestrian loops" if i == 0 else None)
            lo, hi = ped.speed
            ax.annotate(f"{lo:g}-{hi:g} m/s", loop[0], fontsize=6, color="tab:orange")
    for i, traj in enumerate(trajectories):
        traj = np.asarray(traj)
        ax.plot(traj[:, 0], traj[:, 1], "-", lw=1.5, color=f"C{(i + 2) % 10}", label="trajectory" if i == 0 else None)
    for i, traj in enumerate(handler_trajectories):
        traj = np.asarray(traj)
        colour = f"C{(i + 2) % 10}"
        ax.plot(traj[:, 0], traj[:, 1], "--", lw=1.2, color=colour, alpha=0.8,
                label="handler" if i == 0 else None)
        ax.add_patch(Circle(traj[-1], handler_radius, fill=False, color=colour, lw=1))
    for xy, colour, label in ((layout.start_xy, "tab:blue", "start"), (layout.goal_xy, "tab:green", "goal")):
        ax.add_patch(Circle(xy, 0.2, color=colour, alpha=0.8))
        ax.annotate(label, xy + np.array([0.25, 0.1]), fontsize=8, color=colour)
    ax.set_xlim(-w / 2, w / 2)
    ax.set_ylim(-h / 2, h / 2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or f"{layout.name}: {layout.shortest_path_length():.1f} m shortest route")
    ax.legend(loc="lower left", fontsize=6, framealpha=0.8)
    return ax


def render_top_down(env, size: int = 400) -> np.ndarray:
    """An RGB image (size x size) of a loaded environment from the arena's top-down camera."""
    return env.physics.render(height=size, width=size, camera_id="top_down")


def main(out_dir: str) -> None:
    import matplotlib  # lazy, as in draw_layout: the backend must be chosen before pyplot loads

    matplotlib.use("Agg")
    import imageio.v3 as iio
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name in builtin_names():
        layout = Layout.builtin(name)
        ax = draw_layout(layout)
        ax.figure.savefig(out / f"{name}.png", dpi=110, bbox_inches="tight")
        plt.close(ax.figure)
        env = load(name, seed=0)
        env.reset()
        iio.imwrite(out / f"{name}_render.png", render_top_down(env, 360))
        print(f"wrote {out / name}.png and {out / name}_render.png")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/img")
