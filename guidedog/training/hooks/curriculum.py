"""The start curriculum as a reset-time input: the probability that a sub-env's episode starts at a curriculum
cell, written by a policy module and read by the env at reset, annealed by a hook (a :mod:`.scheduled_input`)."""

from __future__ import annotations

from collections.abc import Callable

import torch

from guidedog.envs.batched import RESET_PROBABILITY
from guidedog.training.hooks.scheduled_input import ScheduledInput, ScheduleHook


class ResetProbability(ScheduledInput):
    """Writes ``"reset_probability"`` (float32 ``(*B, 1)``) into every tensordict."""

    def __init__(self, probability: float = 0.0):
        super().__init__(RESET_PROBABILITY, float(probability), torch.float32)


class CurriculumHook(ScheduleHook):
    """Anneals ``module``'s probability to ``schedule(frames)``; logs ``train/curriculum_probability``."""

    def __init__(self, module: ResetProbability, schedule: Callable[[int], float]):
        super().__init__(module, schedule, name="curriculum", metric="curriculum_probability")
