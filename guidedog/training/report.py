"""What a finished run leaves for a report: training plots, a greedy-episode GIF and a trajectory picture."""

from __future__ import annotations

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type


def greedy_episode(run, parts, render: bool, size: int = 240, every: int = 2):
    """One greedy episode from the fixed start on a fresh 1-env env: (xy path, RGB frames, final events)."""
    from guidedog.training.run import EVAL_SEED_OFFSET, build_env

    env = build_env(run.cfg, run.algorithm, run.layout, 1, run.cfg.seed + EVAL_SEED_OFFSET, curriculum=False)
    sim = env.base_env.sim
    import mujoco

    renderer = None
    if render:
        renderer = mujoco.Renderer(sim.model, size, size)
    frames, path = [], []

    def snap(step: int) -> None:
        if renderer is not None and step % every == 0:
            data = sim.batch.get_data(0)  # the state only: compute positions and cameras before drawing
            mujoco.mj_forward(sim.model, data)
            renderer.update_scene(data, camera="top_down")
            frames.append(renderer.render().copy())

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        path.append(td["gps"][0].numpy().copy())
        snap(0)
        for step in range(1, run.cfg.time_limit + 1):
            td = env.step(parts.greedy(td))
            nxt = td["next"]
            path.append(nxt["gps"][0].numpy().copy())
            snap(step)
            if nxt["done"].any():
                break
            td = nxt
    if renderer is not None:
        renderer.close()
    events = {k: bool(nxt[k].any()) for k in ("reached_goal", "fell", "timeout")}
    return np.array(path), frames, events


def write_run_outputs(run, parts) -> dict:
    """Plots from the episode records, and (if ``media``) the greedy GIF and trajectory picture."""
    from guidedog.training.plots import plot_training

    out = {"plots": [str(p) for p in plot_training(run.dir / "episodes.csv", run.dir / "plots")]}
    if not run.cfg.media:
        return out
    import imageio.v3 as iio
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from guidedog.envs.draw import draw_layout

    try:
        path, frames, events = greedy_episode(run, parts, render=True)
    except Exception as e:  # noqa: BLE001 - rendering needs a GL backend; the numbers matter more
        print(f"(no GIF: rendering failed: {e})")
        path, frames, events = greedy_episode(run, parts, render=False)
    outcome = "reached the goal" if events["reached_goal"] else ("fell" if events["fell"] else "timed out")
    ax = draw_layout(run.layout, trajectories=[path],
                     title=f"{run.cfg.algorithm} greedy episode on {run.layout.name}: {outcome} "
                           f"in {len(path) - 1} steps")
    ax.figure.savefig(run.dir / "trajectory.png", dpi=120, bbox_inches="tight")
    plt.close(ax.figure)
    out["trajectory"] = str(run.dir / "trajectory.png")
    if frames:
        iio.imwrite(run.dir / "greedy.gif", np.stack(frames), duration=100, loop=0)
        out["gif"] = str(run.dir / "greedy.gif")
    out["greedy_episode"] = {"steps": len(path) - 1, **events}
    return out
