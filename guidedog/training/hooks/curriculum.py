"""The start curriculum as a reset-time input: a policy module writes the probability, the env reads it at reset.

Why through the policy: TorchRL carries an env's state keys from one step's tensordict to the next, so a value
the collection policy writes ("reset_probability") reaches every reset, and collector worker processes get it
with the policy's weights (a buffer) after each update; setting an attribute on the main process's env copy
never reaches the workers.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from guidedog.envs.batched import RESET_PROBABILITY
from guidedog.training.trainer import Hook, Trainer


class ResetProbability(TensorDictModuleBase):
    """Writes its ``probability`` buffer as ``"reset_probability"`` ``(*B, 1)`` into every tensordict."""

    in_keys: list = []
    out_keys = [RESET_PROBABILITY]

    def __init__(self, probability: float = 0.0):
        super().__init__()
        self.register_buffer("probability", torch.tensor(float(probability)))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        value = self.probability.to(torch.float32).expand(*tensordict.batch_size, 1).clone()
        tensordict.set(RESET_PROBABILITY, value)
        return tensordict

    def set(self, probability: float) -> None:
        self.probability.fill_(float(probability))


class CurriculumHook(Hook):
    """Anneals ``module``'s probability to ``schedule(frames)`` after every batch; logs it."""

    name = "curriculum"

    def __init__(self, module: ResetProbability, schedule: Callable[[int], float]):
        self.module, self.schedule = module, schedule

    def on_start(self, trainer: Trainer) -> None:
        self.module.set(self.schedule(trainer.frames))

    def on_batch(self, trainer: Trainer, batch: TensorDictBase) -> None:
        self.module.set(self.schedule(trainer.frames))

    def on_update(self, trainer: Trainer) -> None:
        trainer.metrics["train/curriculum_probability"] = float(self.module.probability)
