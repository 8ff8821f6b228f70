"""What one training iteration does with a collected batch, per algorithm family.

The :class:`~guidedog.training.trainer.Trainer` loop is the same for everyone; an updater turns an algorithm's
parts (:mod:`guidedog.algorithms.parts`) into ``schedule(batch, frames)`` (time-dependent values, set before
the batch is counted) and ``update(batch, frames) -> metrics``.
"""

from __future__ import annotations

import torch
from torchrl.modules import set_recurrent_mode

from guidedog.algorithms.parts import OffPolicyParts, OnPolicyParts
from guidedog.collectors import make_replay_buffer


def _parameters(optimizer: torch.optim.Optimizer) -> list:
    return [p for g in optimizer.param_groups for p in g["params"]]


def _apply(optimizer: torch.optim.Optimizer, total: torch.Tensor, grad_clip: float | None) -> bool:
    """One optimiser step on ``total``, unless the loss or its gradient is not finite (then no weight moves and
    False is returned, for the caller to count: a NaN or inf loss must never reach the weights)."""
    optimizer.zero_grad()
    if not torch.isfinite(total.detach()).all():
        return False
    total.backward()
    params = _parameters(optimizer)
    norm = (torch.nn.utils.clip_grad_norm_(params, grad_clip) if grad_clip else
            torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params if p.grad is not None])))
    if not torch.isfinite(norm):
        optimizer.zero_grad()
        return False
    optimizer.step()
    return True


def _needed(batch, parts: OnPolicyParts):
    """``batch`` with only the entries a minibatch step reads (all of them when the parts do not say)."""
    return batch if parts.minibatch_keys is None else batch.select(*parts.minibatch_keys, strict=False)


class OnPolicyUpdater:
    """Advantages (GAE) on the fresh batch, then ``epochs`` passes of shuffled minibatch updates."""

    def __init__(self, parts: OnPolicyParts):
        self.parts = parts
        self.frames_per_batch = parts.frames_per_batch
        self.entropy: float | None = None  # the last update's mean entropy, recorded with the next batch
        self.skipped = 0  # minibatch updates skipped for a loss or gradient that was not finite

    def init_random_frames(self, frames: int) -> int:
        return 0

    def schedule(self, batch, frames: int) -> dict:
        schedule = self.parts.schedules(frames) if self.parts.schedules else {}
        schedule["entropy"] = self.entropy
        return schedule

    def update(self, batch, frames: int) -> dict:
        parts = self.parts
        with torch.no_grad():
            parts.advantage(batch)
        flat = _needed(batch, parts).reshape(-1)
        sums: dict[str, float] = {}
        count = 0
        for _ in range(parts.epochs):
            for idx in torch.randperm(flat.numel()).split(parts.minibatch_size):
                count += self._minibatch(flat[idx], sums)
        return self._metrics(sums, count)

    def _minibatch(self, minibatch, sums: dict) -> int:
        """One gradient step on ``minibatch``, its loss terms added to ``sums``; 1 if it was taken, else 0."""
        parts = self.parts
        if parts.trunk is not None:  # the shared trunk once, with gradients; the loss's heads read its output
            minibatch = parts.trunk(minibatch)
        loss_td = parts.loss(minibatch)
        total = sum(v for k, v in loss_td.items() if k.startswith("loss"))
        if not _apply(parts.optimizer, total, parts.grad_clip):
            self.skipped += 1
            return 0
        for k, v in loss_td.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach().float().mean())
        return 1

    def _metrics(self, sums: dict, count: int) -> dict:
        metrics = {f"train/{k}": v / max(count, 1) for k, v in sums.items()}
        self.entropy = metrics.get("train/entropy", self.entropy)
        metrics["train/skipped_updates"] = self.skipped
        return metrics

    def state_dict(self, replay: bool = True) -> dict:
        return {"entropy": self.entropy, "skipped": self.skipped}

    def load_state_dict(self, state: dict) -> None:
        self.entropy = state.get("entropy")
        self.skipped = int(state.get("skipped", 0))


class RecurrentOnPolicyUpdater(OnPolicyUpdater):
    """PPO for a recurrent policy: GAE and the loss in TorchRL's recurrent mode over whole time sequences.

    Shuffling single frames would cut every step off the memory it was acted with (and TorchRL's losses always
    run in recurrent mode: a shuffled 1-D minibatch would be read as one sequence). The ``[..., T]`` batch
    becomes rows of ``T`` steps (one sub-env's stretch of the batch each; ``[W, N, T]`` from several workers is
    ``W * N`` rows); each epoch shuffles the rows into minibatches of ``max(1, minibatch_size // T)`` rows. In
    recurrent mode the LSTM starts every row from the state stored at its first step (what the collector carried
    in from the previous batch: the episode's memory so far, under the weights that acted) and restarts from the
    stored zeros wherever ``is_init`` marks an episode's first step inside the row, so it recomputes exactly
    what collection computed step by step, as long as the weights are the same; gradients flow back through
    time within a row. GAE (which does not set the mode itself) runs the value net the same way over the whole
    batch, and over its "next" observations from the states after each step.
    """

    def update(self, batch, frames: int) -> dict:
        parts = self.parts
        steps = batch.shape[-1]
        with set_recurrent_mode(True):
            with torch.no_grad():
                parts.advantage(batch)
            rows = _needed(batch, parts).reshape(-1, steps)
            per_minibatch = max(1, parts.minibatch_size // steps)
            sums: dict[str, float] = {}
            count = 0
            for _ in range(parts.epochs):
                for idx in torch.randperm(rows.shape[0]).split(per_minibatch):
                    count += self._minibatch(rows[idx], sums)
        return self._metrics(sums, count)


class OffPolicyUpdater:
    """TD updates: on the fresh batch (online), and/or on minibatches replayed from a buffer."""

    def __init__(self, parts: OffPolicyParts):
        self.parts = parts
        self.frames_per_batch = parts.frames_per_batch
        self.replay = make_replay_buffer(parts.replay_size, parts.batch_size) if parts.replay_size else None
        self.skipped = 0  # updates skipped for a loss or gradient that was not finite

    def init_random_frames(self, frames: int) -> int:
        return max(self.parts.learning_starts - frames, 0)

    def schedule(self, batch, frames: int) -> dict:
        if self.parts.exploration is not None:
            self.parts.exploration.step(batch.numel())
        return self.parts.schedules(frames) if self.parts.schedules else {}

    def _gradient_step(self, batch) -> dict:
        parts = self.parts
        loss_td = parts.loss(batch)
        losses = {k: v for k, v in loss_td.items() if k.startswith("loss")}
        if parts.optimizer is not None:
            total = sum(v for v in losses.values() if v.requires_grad)
            if not _apply(parts.optimizer, total, parts.grad_clip):
                self.skipped += 1
                return {"train/skipped_updates": self.skipped}
        if parts.target_updater is not None:
            parts.target_updater.step()
        metrics = {f"train/{k}": float(v.detach().mean()) for k, v in loss_td.items() if v.numel() > 0}
        metrics["train/skipped_updates"] = self.skipped
        return metrics

    def update(self, batch, frames: int) -> dict:
        parts = self.parts
        metrics: dict = {}
        if parts.n_step is not None:
            batch = parts.n_step(batch)
            if batch is None:  # the first n_steps batches only fill the window
                return metrics
        flat = batch.reshape(-1)
        if self.replay is None or parts.online_update:
            metrics = self._gradient_step(flat)
        if self.replay is not None:
            self.replay.extend(flat.select(*parts.replay_keys) if parts.replay_keys else flat)
            if frames >= parts.learning_starts:
                for _ in range(parts.updates_per_batch):
                    metrics = self._gradient_step(self.replay.sample())
        return metrics

    def state_dict(self, replay: bool = True) -> dict:
        """The target updater's step counter, the n-step window and (``replay``) the replay buffer's storage,
        sampler and writer."""
        state = {"target_counter": getattr(self.parts.target_updater, "counter", None), "skipped": self.skipped}
        if self.parts.n_step is not None:
            state["n_step"] = self.parts.n_step.state_dict()
        if replay and self.replay is not None:
            state["replay"] = self.replay.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.skipped = int(state.get("skipped", 0))
        if state.get("target_counter") is not None:
            self.parts.target_updater.counter = state["target_counter"]
        if "n_step" in state and self.parts.n_step is not None:
            self.parts.n_step.load_state_dict(state["n_step"])
        if "replay" in state and self.replay is not None:
            self.replay.load_state_dict(state["replay"])

    @property
    def replay_bytes(self) -> int:
        """Bytes the replay buffer's storage holds now (0 without one)."""
        storage = getattr(self.replay, "_storage", None)
        data = getattr(storage, "_storage", None)
        return int(data.bytes()) if data is not None and hasattr(data, "bytes") else 0


def make_updater(family: str, parts):
    """The updater of an algorithm family ("on_policy" | "off_policy"; on-policy parts marked ``recurrent`` get
    :class:`RecurrentOnPolicyUpdater`)."""
    updaters = {"on_policy": OnPolicyUpdater, "off_policy": OffPolicyUpdater}
    if family not in updaters:
        raise ValueError(f"unknown algorithm family {family!r}; known: {sorted(updaters)}")
    if family == "on_policy" and getattr(parts, "recurrent", False):
        return RecurrentOnPolicyUpdater(parts)
    return updaters[family](parts)
