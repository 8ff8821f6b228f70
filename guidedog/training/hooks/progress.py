"""The progress bar (tqdm): frames, episodes, running success and return, evaluation lines."""

from __future__ import annotations

import numpy as np
from tensordict import TensorDictBase
from tqdm import tqdm

from guidedog.training.trainer import Hook, Trainer


class ProgressHook(Hook):
    name = "progress"

    def __init__(self, description: str, enabled: bool = True):
        self.description, self.enabled = description, enabled
        self.bar: tqdm | None = None

    def on_start(self, trainer: Trainer) -> None:
        self.bar = tqdm(total=trainer.total_frames, initial=trainer.frames, unit="frame", dynamic_ncols=True,
                        disable=not self.enabled, desc=self.description)

    def on_batch(self, trainer: Trainer, batch: TensorDictBase) -> None:
        self.bar.update(batch.numel())

    def on_update(self, trainer: Trainer) -> None:
        records = trainer.hook_named("records")
        if records is not None and records.recent:
            self.bar.set_postfix(episodes=records.recorder.episodes, success=f"{records.success_rate:.0%}",
                                 ret=f"{np.mean([r['return'] for r in records.recent]):.1f}")
        result = trainer.state.get("evaluation")
        if result is not None:
            team = f", team {result['team_success_rate']:.0%}" if "team_success_rate" in result else ""
            self.write(f"[eval @ {trainer.frames} frames] success {result['success_rate']:.0%} "
                       f"(collision-free {result['collision_free_success_rate']:.0%}{team}), SPL {result['spl']:.2f}, "
                       f"steps {result['steps']:.0f}, collisions {result['collisions']:.1f}, "
                       f"return {result['return']:.1f}")

    def write(self, text: str) -> None:
        if self.bar is not None and self.enabled:
            self.bar.write(text)

    def on_end(self, trainer: Trainer) -> None:
        if self.bar is not None:
            self.bar.close()
