"""Checkpoints as a hook: ``last.pt`` after every evaluation and at the end, ``best.pt`` when it improved."""

from __future__ import annotations

from pathlib import Path

from guidedog.training.trainer import Hook, Trainer


class CheckpointHook(Hook):
    """Writes into ``folder`` (``checkpoints/``). Put it after the evaluation hook, whose result it follows.
    ``snapshots``: also ``frames_<N>.pt`` (weights only) at every evaluation, for learning curves measured later."""

    name = "checkpoint"

    def __init__(self, folder: str | Path, snapshots: bool = False):
        self.folder = Path(folder)
        self.snapshots = snapshots

    def on_update(self, trainer: Trainer) -> None:
        if "evaluation" in trainer.state:
            if trainer.state.get("improved"):
                trainer.save(self.folder / "best.pt", full=False)  # for evaluation: no world, no replay
            if self.snapshots:
                trainer.save(self.folder / f"frames_{trainer.frames}.pt", full=False)
            trainer.save(self.folder / "last.pt")

    def on_end(self, trainer: Trainer) -> None:
        trainer.save(self.folder / "last.pt")
