"""Weight averaging as a hook: the final policy is the mean of the weights after every update from a frame on.

Why: a PPO fine-tune's greedy policy swings from one evaluation to the next (the handler recipe's team success
between 30% and 90% at 10-episode evaluations), and its final weights are one draw of that swing. Averaging the
iterates steadies it (Nikishin et al. 2018, "Improving stability in deep reinforcement learning with weight
averaging"; Izmailov et al. 2018, SWA). Measured offline with ``benchmarks/average_snapshots.py`` on the handler
recipe's bigger learner: team success 62% -> 75% (seed 1) and 80% -> 88% (seed 2), docs/handler.md.
"""

from __future__ import annotations

import torch

from guidedog.training.trainer import Hook, Trainer


class WeightAverageHook(Hook):
    """From ``start`` frames on, keeps the running mean of every floating-point tensor of ``modules`` (their
    state dicts), one sample per update; after the last update, before the final evaluation, checkpoint and
    summary (put it before the evaluation hook), loads the mean into the modules: the run's final policy
    (``last.pt``) is the average. Periodic evaluations before the end see the weights as they are. The mean is
    saved in checkpoints, so a resumed run averages on."""

    name = "weight_average"

    def __init__(self, modules: dict, start: int):
        if start < 1:
            raise ValueError(f"weight averaging starts at a frame >= 1, got {start}")
        self.modules, self.start = modules, int(start)
        self.count = 0
        self.mean: dict[str, dict[str, torch.Tensor]] = {}
        self.applied = False

    def on_update(self, trainer: Trainer) -> None:
        if trainer.frames >= self.start and not self.applied:
            self.count += 1
            for name, module in self.modules.items():
                means = self.mean.setdefault(name, {})
                for key, value in module.state_dict().items():
                    if not value.is_floating_point():
                        continue
                    if key in means:
                        means[key] += (value.detach().double() - means[key]) / self.count
                    else:
                        means[key] = value.detach().double().clone()
        if trainer.done:
            self.apply(trainer)

    def on_end(self, trainer: Trainer) -> None:
        self.apply(trainer)  # a run a hook stopped after this hook's on_update

    def apply(self, trainer: Trainer) -> None:
        """Load the mean into the modules (once); a run that ended before ``start`` keeps its weights."""
        if self.applied or not self.count:
            return
        for name, module in self.modules.items():
            state = module.state_dict()
            state.update({k: v.to(state[k].dtype) for k, v in self.mean.get(name, {}).items()})
            module.load_state_dict(state)
        self.applied = True
        trainer.metrics["train/averaged_updates"] = self.count

    def state_dict(self) -> dict:
        return {"count": self.count, "mean": self.mean}

    def load_state_dict(self, state: dict) -> None:
        """The mean so far; a finished run resumed for more frames averages on from it and loads it again at
        its new end."""
        self.count = int(state.get("count", 0))
        self.mean = state.get("mean", {})
