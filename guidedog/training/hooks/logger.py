"""The metrics logger as a hook: one TorchRL logger (CSV, TensorBoard, wandb offline) fed every iteration."""

from __future__ import annotations

import time

from guidedog.logging import log_metrics
from guidedog.training.trainer import Hook, Trainer


class LoggerHook(Hook):
    """Logs ``trainer.metrics`` (plus schedule values, frames per second) at ``trainer.frames``. Put it after
    the hooks that add metrics."""

    name = "logger"

    def __init__(self, logger):
        self.logger = logger
        self.started = time.time()
        self.start_frames = 0

    def on_start(self, trainer: Trainer) -> None:
        self.started, self.start_frames = time.time(), trainer.frames

    def on_update(self, trainer: Trainer) -> None:
        metrics = trainer.metrics
        metrics.update({f"train/{k}": v for k, v in trainer.schedule.items() if v is not None})
        elapsed = max(time.time() - self.started, 1e-9)
        metrics["train/frames_per_second"] = (trainer.frames - self.start_frames) / elapsed
        log_metrics(self.logger, metrics, trainer.frames)

    def on_end(self, trainer: Trainer) -> None:
        close = getattr(self.logger, "close", None) or getattr(getattr(self.logger, "experiment", None), "finish",
                                                               None)
        if callable(close):
            try:
                close()
            except Exception:  # noqa: BLE001 - a logger failing to close must not lose the summary
                pass
