"""``end_on`` from a frame count on: training episodes end at a collision only in the run's late phase.

Why: ending episodes at the first collision from the start leaves a policy that never learns what to do after one
(docs/generalisation.md), while a fine-tune with it cut the held-out pedestrian contacts threefold. Switching it on
late does that inside one run's budget. The switch travels as the curriculum's probability does: a policy module
writes ``"end_on_active"`` into every step's tensordict and the env reads it, so collector workers see it with
the policy's weights.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from guidedog.envs.batched import END_ON_ACTIVE
from guidedog.training.trainer import Hook, Trainer


class EndOnSwitch(TensorDictModuleBase):
    """Writes its ``active`` buffer as ``"end_on_active"`` ``(*B, 1)`` into every tensordict."""

    in_keys: list = []
    out_keys = [END_ON_ACTIVE]

    def __init__(self, active: bool = False):
        super().__init__()
        self.register_buffer("active", torch.tensor(bool(active)))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(END_ON_ACTIVE, self.active.expand(*tensordict.batch_size, 1).clone())
        return tensordict

    def set(self, active: bool) -> None:
        self.active.fill_(bool(active))


class EndOnHook(Hook):
    """Switches ``module`` on once the run has collected ``start`` frames (and on resume past them); logs it."""

    name = "end_on"

    def __init__(self, module: EndOnSwitch, start: int):
        self.module, self.start = module, int(start)

    def on_start(self, trainer: Trainer) -> None:
        self.module.set(trainer.frames >= self.start)

    def on_batch(self, trainer: Trainer, batch: TensorDictBase) -> None:
        self.module.set(trainer.frames >= self.start)

    def on_update(self, trainer: Trainer) -> None:
        trainer.metrics["train/end_on_active"] = float(self.module.active)
