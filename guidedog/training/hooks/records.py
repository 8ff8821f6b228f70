"""Episode records as a hook: one ``episodes.csv`` row per finished training episode, flushed as it ends."""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
from tensordict import TensorDictBase

from guidedog.logging import EpisodeRecorder
from guidedog.training.trainer import Hook, Trainer


class RecordsHook(Hook):
    """Writes the finished episodes of every batch (with the schedule's epsilon / lr / entropy) and adds the
    running success and return over the last ``window`` episodes to the metrics."""

    name = "records"

    def __init__(self, path: str | Path, algorithm: str, layout: str, seed: int, route_length: float,
                 window: int = 100, handler: bool = False):
        self.args = (Path(path), algorithm, layout, seed, route_length)
        self.handler = handler  # a world with the handler: its columns too
        self.recorder: EpisodeRecorder | None = None
        self.recent: deque = deque(maxlen=window)
        self.diverged = 0  # episodes whose physics broke down (ended, their sub-env reset)

    def on_start(self, trainer: Trainer) -> None:
        self.recorder = EpisodeRecorder(*self.args, handler=self.handler)

    def on_batch(self, trainer: Trainer, batch: TensorDictBase) -> None:
        s = trainer.schedule
        rows = self.recorder.add_batch(batch, trainer.frames, epsilon=s.get("epsilon"), lr=s.get("lr"),
                                       entropy=s.get("entropy"))
        self.recent.extend(rows)
        self.diverged += sum(int(r.get("diverged") or 0) for r in rows)

    def on_update(self, trainer: Trainer) -> None:
        m = trainer.metrics
        if self.recent:
            m["train/success_rate_100"] = self.success_rate
            m["train/return_100"] = float(np.mean([r["return"] for r in self.recent]))
        m["train/episodes"] = self.recorder.episodes
        m["train/diverged_episodes"] = self.diverged

    @property
    def success_rate(self) -> float:
        return float(np.mean([r["reached_goal"] for r in self.recent])) if self.recent else float("nan")

    def on_end(self, trainer: Trainer) -> None:
        if self.recorder is not None:
            self.recorder.close()

    def state_dict(self) -> dict:
        return {"recent": list(self.recent), "diverged": self.diverged}

    def load_state_dict(self, state: dict) -> None:
        self.recent.extend(state.get("recent", []))
        self.diverged = int(state.get("diverged", 0))
