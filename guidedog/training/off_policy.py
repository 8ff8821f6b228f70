"""The off-policy loop (tabular Q-learning, DQN, and any algorithm with :class:`OffPolicyParts`)."""

from __future__ import annotations

import torch

from guidedog.algorithms.parts import OffPolicyParts
from guidedog.training.run import Run


def _gradient_step(parts: OffPolicyParts, batch) -> dict:
    loss_td = parts.loss(batch)
    losses = {k: v for k, v in loss_td.items() if k.startswith("loss")}
    if parts.optimizer is not None:
        total = sum(v for v in losses.values() if v.requires_grad)
        parts.optimizer.zero_grad()
        total.backward()
        if parts.grad_clip:
            torch.nn.utils.clip_grad_norm_(
                [p for g in parts.optimizer.param_groups for p in g["params"]], parts.grad_clip)
        parts.optimizer.step()
    if parts.target_updater is not None:
        parts.target_updater.step()
    return {f"train/{k}": float(v.detach().mean()) for k, v in loss_td.items() if v.numel() > 0}


def train_off_policy(run: Run, parts: OffPolicyParts) -> None:
    from guidedog.collectors import make_replay_buffer

    collector = run.start(parts, init_random_frames=max(parts.learning_starts - run.frames, 0))
    if collector is None:
        return
    replay = make_replay_buffer(parts.replay_size, parts.batch_size) if parts.replay_size else None
    with run.progress():
        for batch in collector:
            if parts.exploration is not None:
                parts.exploration.step(batch.numel())
            schedule = parts.schedules(run.frames) if parts.schedules else {}
            run.after_collect(batch, schedule)
            metrics: dict = {}
            flat = batch.reshape(-1)
            if replay is None or parts.online_update:
                metrics = _gradient_step(parts, flat)
            if replay is not None:
                replay.extend(flat.select(*parts.replay_keys) if parts.replay_keys else flat)
                if run.frames >= parts.learning_starts:
                    for _ in range(parts.updates_per_batch):
                        metrics = _gradient_step(parts, replay.sample())
            run.after_update(parts, metrics, schedule)
            if run.done:
                break
    collector.shutdown()
