"""The end of a run: training plots, the greedy episode's media, ``summary.json`` and a printed summary."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

from guidedog.logging import to_jsonable
from guidedog.training.media import episode_media
from guidedog.training.plots import plot_training
from guidedog.training.run_folder import write_atomic
from guidedog.training.trainer import Hook, Trainer


class SummaryHook(Hook):
    """Needs the evaluation hook (its last result is the final evaluation; it runs one if there is none).
    ``media_env`` builds a 1-env env for the GIF and trajectory picture (None: no media)."""

    name = "summary"

    def __init__(self, folder: str | Path, info: dict, layout, greedy, time_limit: int,
                 media_env: Callable | None = None):
        self.folder, self.info, self.layout = Path(folder), dict(info), layout
        self.greedy, self.time_limit, self.media_env = greedy, time_limit, media_env
        self.started = time.time()
        self.summary: dict = {}

    def on_end(self, trainer: Trainer) -> None:
        evaluation = trainer.hook_named("evaluation")
        final = evaluation.evaluations[-1] if evaluation.evaluations else evaluation.run(trainer)
        summary = {
            **self.info, "frames": trainer.frames, "episodes": trainer.episodes,
            "wall_seconds": round(time.time() - self.started, 1), "stop_reason": trainer.stop_reason,
            "final_greedy_eval": final, "best_greedy_eval": evaluation.best, "run_dir": str(self.folder),
            "plots": [str(p) for p in plot_training(self.folder / "episodes.csv", self.folder / "plots")],
        }
        if self.media_env is not None:
            env = self.media_env()
            summary.update(episode_media(env, self.greedy, self.time_limit, self.layout, self.folder,
                                         f"{self.info['algorithm']} greedy episode"))
            env.close()
        write_atomic(self.folder / "summary.json", json.dumps(to_jsonable(summary), indent=2) + "\n")
        self.summary = summary
        print(format_summary(summary))


def format_summary(summary: dict) -> str:
    e, nan = summary["final_greedy_eval"], float("nan")
    return "\n".join([
        f"\n{summary['algorithm']} on {summary['layout']} (seed {summary['seed']}): {summary['frames']} frames, "
        f"{summary['episodes']} training episodes, {summary['wall_seconds']:.0f} s",
        f"greedy policy from the fixed start over {e.get('episodes', 0)} episodes: "
        f"success {e.get('success_rate', nan):.0%} (collision-free {e.get('collision_free_success_rate', nan):.0%}"
        + (f", team {e['team_success_rate']:.0%}" if "team_success_rate" in e else "") + "), "
        f"SPL {e.get('spl', nan):.2f}, median steps to goal {e.get('median_steps_to_goal', nan):.0f}, "
        f"collisions/episode {e.get('collisions', nan):.2f}, falls/episode {e.get('fell', nan):.2f}",
        f"best greedy success {summary['best_greedy_eval'].get('success_rate', nan):.0%} "
        f"(checkpoints/best.pt); run folder: {summary['run_dir']}",
    ])
