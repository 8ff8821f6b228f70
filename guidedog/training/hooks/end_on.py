"""``end_on`` from a frame count on: training episodes end at a collision only in the run's late phase.

Why: ending episodes at the first collision from the start leaves a policy that never learns what to do after one
(docs/generalisation.md), while a fine-tune with it cut the held-out pedestrian contacts threefold. Switching it on
late does that inside one run's budget. The switch is a :mod:`.scheduled_input`, as the curriculum's probability
is: the env masks ``end_on`` with ``"end_on_active"`` at every step, and collector workers get it with the
policy's weights.
"""

from __future__ import annotations

import torch

from guidedog.envs.batched import END_ON_ACTIVE
from guidedog.training.hooks.scheduled_input import ScheduledInput, ScheduleHook


class EndOnSwitch(ScheduledInput):
    """Writes ``"end_on_active"`` (bool ``(*B, 1)``) into every tensordict."""

    def __init__(self, active: bool = False):
        super().__init__(END_ON_ACTIVE, bool(active), torch.bool)


class EndOnHook(ScheduleHook):
    """Switches ``module`` on once the run has collected ``start`` frames; logs ``train/end_on_active``."""

    def __init__(self, module: EndOnSwitch, start: int):
        self.start = int(start)
        super().__init__(module, self._active, name="end_on", metric="end_on_active")

    def _active(self, frames: int) -> bool:
        return frames >= self.start
