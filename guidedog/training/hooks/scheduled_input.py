"""An env input that follows a schedule of the run's frames: a policy module writes it, a hook sets it.

Why through the policy: TorchRL carries the keys the collection policy writes into each step's tensordict, where
the env reads them (at reset or at every step), and collector worker processes and Ray actors get the module's
buffer with the policy's weights after each update; setting an attribute on the main process's env copy never
reaches them. The start curriculum's probability (:mod:`.curriculum`) and ``end_on_from``'s switch
(:mod:`.end_on`) are two such inputs.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from guidedog.training.trainer import Hook, Trainer


class ScheduledInput(TensorDictModuleBase):
    """Writes its ``value`` buffer (a scalar of ``dtype``) as ``key``, shaped ``(*B, 1)``, into every tensordict."""

    in_keys: list = []

    def __init__(self, key: str, value: float | bool, dtype: torch.dtype):
        super().__init__()
        self.key, self.out_keys = key, [key]
        self.register_buffer("value", torch.tensor(value, dtype=dtype))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.key, self.value.expand(*tensordict.batch_size, 1).clone())
        return tensordict

    def set(self, value: float | bool) -> None:
        self.value.fill_(value)


class ScheduleHook(Hook):
    """Sets ``module`` to ``schedule(frames)`` on start (so a resumed run picks up where it was) and after every
    batch; logs it as ``train/<metric>``."""

    def __init__(self, module: ScheduledInput, schedule: Callable[[int], float | bool], name: str, metric: str):
        self.module, self.schedule, self.name, self.metric = module, schedule, name, f"train/{metric}"

    def on_start(self, trainer: Trainer) -> None:
        self.module.set(self.schedule(trainer.frames))

    def on_batch(self, trainer: Trainer, batch: TensorDictBase) -> None:
        self.module.set(self.schedule(trainer.frames))

    def on_update(self, trainer: Trainer) -> None:
        trainer.metrics[self.metric] = float(self.module.value)
