"""Pictures of a policy: one greedy episode as frames (GIF or MP4 through imageio) and as a trajectory plot."""

from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import matplotlib
import mujoco
import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from guidedog.envs.draw import draw_layout

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - after choosing the headless backend


def greedy_episode(env, policy, time_limit: int, render: bool, size: int = 240, every: int = 2,
                   handler_path: list | None = None):
    """One greedy episode on a 1-env batched ``env``: (xy path, RGB frames, final events and the count of macros
    with a collision). With the handler in the world, its path is appended to ``handler_path`` (a list) if given;
    the frames show it and the harness."""
    sim = env.base_env.sim
    renderer = mujoco.Renderer(sim.model, size, size) if render else None
    frames, path, collisions = [], [], 0

    def follow() -> None:
        if handler_path is not None and sim.handler_positions is not None:
            handler_path.append(sim.handler_positions[0])

    def snap(step: int) -> None:
        if renderer is not None and step % every == 0:
            data = sim.batch.get_data(0)  # the state only: compute positions and cameras before drawing
            mujoco.mj_forward(sim.model, data)
            renderer.update_scene(data, camera="top_down")
            frames.append(renderer.render().copy())

    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.reset()
            path.append(td["gps"][0].numpy().copy())
            follow()
            snap(0)
            for step in range(1, time_limit + 1):
                td = env.step(policy(td))
                nxt = td["next"]
                collisions += int(nxt["collision"].sum())
                path.append(nxt["gps"][0].numpy().copy())
                follow()
                snap(step)
                if nxt["done"].any():
                    break
                td = nxt
    finally:
        if renderer is not None:
            renderer.close()
    events = {**{k: bool(nxt[k].any()) for k in ("reached_goal", "fell", "timed_out")}, "collisions": collisions}
    return np.array(path), frames, events


def write_video(path: str | Path, frames: list, fps: int = 10) -> Path:
    """Frames as a GIF or (by suffix ``.mp4``, through imageio-ffmpeg) an MP4."""
    path = Path(path)
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, np.stack(frames), duration=1000 // fps, loop=0)
    else:
        iio.imwrite(path, np.stack(frames), fps=fps)
    return path


def write_trajectory(path: str | Path, layout, xy: np.ndarray, title: str,
                     handler_xy: np.ndarray | None = None) -> Path:
    """The top-down picture of one episode's path (and its handler's, when given)."""
    ax = draw_layout(layout, trajectories=[xy], title=title,
                     handler_trajectories=() if handler_xy is None or not len(handler_xy) else [handler_xy])
    ax.figure.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(ax.figure)
    return Path(path)


def outcome(events: dict) -> str:
    return "reached the goal" if events["reached_goal"] else ("fell" if events["fell"] else "timed out")


def episode_media(env, policy, time_limit: int, layout, folder: str | Path, label: str,
                  video: str = "greedy.gif") -> dict:
    """The greedy GIF (if rendering works: it needs a GL backend) and trajectory picture of one episode."""
    folder = Path(folder)
    handler: list = []
    try:
        xy, frames, events = greedy_episode(env, policy, time_limit, render=True, handler_path=handler)
    except Exception as e:  # noqa: BLE001 - rendering needs a GL backend; the numbers matter more
        print(f"(no video: rendering failed: {e})")
        handler.clear()
        xy, frames, events = greedy_episode(env, policy, time_limit, render=False, handler_path=handler)
    out = {"trajectory": str(write_trajectory(folder / "trajectory.png", layout, xy,
                                              f"{label} on {layout.name}: {outcome(events)} in {len(xy) - 1} steps",
                                              np.array(handler) if handler else None))}
    if frames:
        out["gif"] = str(write_video(folder / video, frames))
    out["greedy_episode"] = {"steps": len(xy) - 1, **events}
    return out
