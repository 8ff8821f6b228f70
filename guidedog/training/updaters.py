"""What one training iteration does with a collected batch, per algorithm family.

The :class:`~guidedog.training.trainer.Trainer` loop is the same for everyone; an updater turns an algorithm's
parts (:mod:`guidedog.algorithms.parts`) into ``schedule(batch, frames)`` (time-dependent values, set before
the batch is counted) and ``update(batch, frames) -> metrics``.
"""

from __future__ import annotations

import torch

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
        flat = batch.reshape(-1)
        sums: dict[str, float] = {}
        count = 0
        for _ in range(parts.epochs):
            for idx in torch.randperm(flat.numel()).split(parts.minibatch_size):
                loss_td = parts.loss(flat[idx])
                total = sum(v for k, v in loss_td.items() if k.startswith("loss"))
                if not _apply(parts.optimizer, total, parts.grad_clip):
                    self.skipped += 1
                    continue
                for k, v in loss_td.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach().float().mean())
                count += 1
        metrics = {f"train/{k}": v / max(count, 1) for k, v in sums.items()}
        self.entropy = metrics.get("train/entropy", self.entropy)
        metrics["train/skipped_updates"] = self.skipped
        return metrics

    def state_dict(self, replay: bool = True) -> dict:
        return {"entropy": self.entropy, "skipped": self.skipped}

    def load_state_dict(self, state: dict) -> None:
        self.entropy = state.get("entropy")
        self.skipped = int(state.get("skipped", 0))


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
        """The target updater's step counter and (``replay``) the replay buffer's storage, sampler and writer."""
        state = {"target_counter": getattr(self.parts.target_updater, "counter", None), "skipped": self.skipped}
        if replay and self.replay is not None:
            state["replay"] = self.replay.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.skipped = int(state.get("skipped", 0))
        if state.get("target_counter") is not None:
            self.parts.target_updater.counter = state["target_counter"]
        if "replay" in state and self.replay is not None:
            self.replay.load_state_dict(state["replay"])

    @property
    def replay_bytes(self) -> int:
        """Bytes the replay buffer's storage holds now (0 without one)."""
        storage = getattr(self.replay, "_storage", None)
        data = getattr(storage, "_storage", None)
        return int(data.bytes()) if data is not None and hasattr(data, "bytes") else 0


def make_updater(family: str, parts):
    """The updater of an algorithm family ("on_policy" | "off_policy")."""
    updaters = {"on_policy": OnPolicyUpdater, "off_policy": OffPolicyUpdater}
    if family not in updaters:
        raise ValueError(f"unknown algorithm family {family!r}; known: {sorted(updaters)}")
    return updaters[family](parts)
