"""The training loop every algorithm shares: collect a batch, update, and let hooks do everything around it.

Why hooks: evaluation, checkpoints, episode records, the progress bar, the logger and the summary are each one
:class:`Hook` (Stable-Baselines3's callbacks and TorchRL's trainer hooks are the model), so a user adds a custom
metric or early stopping from their own code, ``train("ppo", hooks=[MyHook()])``, without editing the library.
What differs between algorithm families is only the update (:mod:`guidedog.training.updaters`).
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase

from guidedog.collectors import make_collector
from guidedog.training.checkpoint import restore_state, save_checkpoint


class Hook:
    """Something done around the loop. Override what you need; every method gets the :class:`Trainer`.

    - ``on_start``: before the first batch (after a resume has restored the run).
    - ``on_batch``: a batch was collected (``trainer.batch``, ``trainer.frames`` already counts it); runs
      before the update.
    - ``on_update``: the update is done; ``trainer.metrics`` holds this iteration's metrics (add to it).
    - ``on_end``: the budget is spent or a hook called ``trainer.stop(...)``.

    ``state_dict``/``load_state_dict``: what this hook needs to continue after a resume (saved in checkpoints
    under ``name``).
    """

    name: str = ""

    def on_start(self, trainer: Trainer) -> None: ...

    def on_batch(self, trainer: Trainer, batch: TensorDictBase) -> None: ...

    def on_update(self, trainer: Trainer) -> None: ...

    def on_end(self, trainer: Trainer) -> None: ...

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None: ...

    @property
    def key(self) -> str:
        return self.name or type(self).__name__


class Trainer:
    """Runs ``updater`` on batches collected from ``env`` with ``policy`` until ``total_frames`` (or
    ``max_episodes`` finished episodes, or a hook's :meth:`stop`).

    ``env`` is the training env, or a picklable callable that builds it when collection is remote: ``num_workers >
    1`` (one :class:`~torchrl.collectors.MultiSyncCollector` process each) or ``collector="ray"``
    (``num_collectors`` Ray actors of TorchRL's ``RayCollector``); weights are pushed to them after every update.
    ``modules``/``optimizers`` are what checkpoints hold besides the updater's and hooks' own state.
    ``torch_threads``: torch's threads for the run (restored at the end); ``update_threads``: for the updates only
    (a synchronous collector's env waits while the learner steps, so the update can have every core).
    """

    def __init__(self, env, policy, updater, *, total_frames: int, max_episodes: int = 0,
                 hooks: Sequence[Hook] = (), modules: dict | None = None, optimizers: dict | None = None,
                 meta: dict | None = None, run_dir: str | Path | None = None, num_workers: int = 1,
                 torch_threads: int | None = 1, update_threads: int | None = None, seed: int | None = None,
                 replay_limit_mb: float = 1024,
                 collector: str = "local", num_collectors: int = 1):
        self.env, self.policy, self.updater = env, policy, updater
        self.total_frames, self.max_episodes = int(total_frames), int(max_episodes)
        self.hooks = list(hooks)
        keys = [h.key for h in self.hooks]
        if len(set(keys)) != len(keys):
            raise ValueError(f"hooks need distinct names for their checkpoint state, got {keys}")
        self.modules, self.optimizers = dict(modules or {}), dict(optimizers or {})
        self.meta = dict(meta or {})
        self.dir = Path(run_dir) if run_dir is not None else None
        self.num_workers, self.torch_threads, self.seed = int(num_workers), torch_threads, seed
        self.update_threads = update_threads
        self.collector_kind, self.num_collectors = collector, int(num_collectors)
        self.frames = 0
        self.episodes = 0
        self.batch: TensorDictBase | None = None
        self.schedule: dict = {}
        self.metrics: dict = {}
        self.stop_reason: str | None = None
        self.collector = None
        self.state: dict = {}  # per-iteration facts hooks share (e.g. "evaluation": the result just computed)
        self.replay_limit_mb = replay_limit_mb
        self._last_carrier: TensorDictBase | None = None  # the collector's carried tensordict when it stopped
        self._pending: dict | None = None  # world state and RNGs of a checkpoint, applied once the collector exists

    @property
    def remote(self) -> bool:
        """Collection happens in other processes (workers or Ray actors), each with its own env and policy copy."""
        return self.num_workers > 1 or self.collector_kind == "ray"

    # ------------------------------------------------------------------ budget
    @property
    def remaining_frames(self) -> int:
        return max(self.total_frames - self.frames, 0)

    @property
    def done(self) -> bool:
        """The frame budget or the episode budget is spent, or a hook asked to stop."""
        episodes_spent = self.max_episodes > 0 and self.episodes >= self.max_episodes
        return self.remaining_frames == 0 or episodes_spent or self.stop_reason is not None

    def stop(self, reason: str) -> None:
        """End training after this iteration's hooks (early stopping)."""
        self.stop_reason = str(reason)

    # ------------------------------------------------------------------ loop
    def fit(self) -> Trainer:
        previous_threads = torch.get_num_threads()
        if self.torch_threads:
            torch.set_num_threads(self.torch_threads)
        try:
            self._call("on_start")
            if not self.done:
                self._collect_and_update()
            self._call("on_end")
        finally:
            torch.set_num_threads(previous_threads)
        return self

    def _collect_and_update(self) -> None:
        fpb = self.updater.frames_per_batch
        whole_batches = -(-self.remaining_frames // fpb) * fpb  # TorchRL collects whole batches anyway
        self.collector = make_collector(self.env, self.policy, frames_per_batch=fpb, total_frames=whole_batches,
                                        num_workers=self.num_workers,
                                        init_random_frames=self.updater.init_random_frames(self.frames),
                                        seed=self.seed if self.remote else None, collector=self.collector_kind,
                                        num_collectors=self.num_collectors)
        self._apply_pending()
        try:
            for batch in self.collector:
                self.state = {}
                self.schedule = self.updater.schedule(batch, self.frames)
                self.frames += batch.numel()
                self.episodes += int(batch["next", "done"].sum())
                self.batch = batch
                self._call("on_batch", batch)
                with self._update_threads():
                    self.metrics = self.updater.update(batch, self.frames)
                if self.remote:
                    self.collector.update_policy_weights_()
                self._call("on_update")
                if self.done:
                    break
        finally:
            carrier = getattr(self.collector, "_carrier", None)
            self._last_carrier = carrier.clone() if carrier is not None and not self.remote else None
            if self.collector_kind == "ray":
                self.collector.shutdown()  # stops the actors (their envs with them) and a Ray it started
            else:
                self.collector.shutdown(close_env=self.num_workers > 1)
            self.collector = None

    @contextmanager
    def _update_threads(self):
        """``update_threads`` torch threads for the gradient steps only: the update has the cores to itself while
        the env waits, and collection keeps ``torch_threads`` (the policy's forward on one step's observations is
        small, and the physics has threads of its own)."""
        if not self.update_threads:
            yield
            return
        during = torch.get_num_threads()
        torch.set_num_threads(self.update_threads)
        try:
            yield
        finally:
            torch.set_num_threads(during)

    def _call(self, event: str, *args) -> None:
        for hook in self.hooks:
            getattr(hook, event)(self, *args)

    def hook_named(self, name: str) -> Hook | None:
        """The hook whose ``key`` is ``name`` (e.g. "evaluation", "records"), or None."""
        return next((h for h in self.hooks if h.key == name), None)

    # ------------------------------------------------------------------ checkpoints
    def _world(self):
        """The single-process env's own state holder (the batched guide-dog env under its transforms), or None."""
        if self.remote:
            return None
        base = getattr(self.env, "base_env", self.env)
        return base if hasattr(base, "get_state") else None

    def state_dict(self, full: bool = True) -> dict:
        """Everything this run's future depends on. ``full``: also the world (every sub-env's physics, pedestrians
        and random streams, and the collector's carried tensordict: observations and episode statistics so far)
        and the replay buffer (if it holds at most ``replay_limit_mb``), so a resume continues bit for bit."""
        replay = full and getattr(self.updater, "replay_bytes", 0) <= self.replay_limit_mb * 2**20
        state = {
            "meta": self.meta,
            "counters": {"frames": self.frames, "episodes": self.episodes},
            "modules": {k: m.state_dict() for k, m in self.modules.items()},
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items() if o is not None},
            "updater": self.updater.state_dict(replay=replay),
            "hooks": {h.key: h.state_dict() for h in self.hooks},
            "rng": {"torch": torch.get_rng_state(), "python": random.getstate(),
                    "numpy": np.random.get_state()},  # noqa: NPY002 - the global one libraries draw from
        }
        world = self._world()
        if full and world is not None:
            carrier = getattr(self.collector, "_carrier", None) if self.collector is not None else self._last_carrier
            state["world"] = {"env": world.get_state(), "carrier": None if carrier is None else carrier.clone()}
        return state

    def save(self, path: str | Path, full: bool = True) -> None:
        """Write a checkpoint (atomically); ``full=False`` leaves out the world and the replay buffer."""
        save_checkpoint(path, self.state_dict(full))

    def load_state_dict(self, state: dict, path: str | Path = "checkpoint") -> None:
        """Restore from a checkpoint's state (as :func:`~guidedog.training.checkpoint.load_checkpoint` returns).
        The world and the random streams are applied when the collector has been built (building it resets the
        envs and may draw random numbers), so the run continues where the checkpoint left it."""
        restore_state(state, self.modules, self.optimizers, path)
        self.frames = int(state["counters"]["frames"])
        self.episodes = int(state["counters"].get("episodes", 0))
        self.updater.load_state_dict(state.get("updater", {}))
        saved_hooks = state.get("hooks", {})
        for hook in self.hooks:
            if hook.key in saved_hooks:
                hook.load_state_dict(saved_hooks[hook.key])
        self._pending = {"rng": state["rng"], "world": state.get("world") if self._world() is not None else None}
        if self._pending["world"] is None:
            self._apply_pending()

    def _apply_pending(self) -> None:
        if self._pending is None:
            return
        world = self._pending["world"]
        if world is not None:
            self._world().set_state(world["env"])
            if world["carrier"] is not None and self.collector is not None:
                self.collector._carrier.update(world["carrier"])
        rng = self._pending["rng"]
        torch.set_rng_state(rng["torch"])
        random.setstate(rng["python"])
        if "numpy" in rng:
            np.random.set_state(rng["numpy"])  # noqa: NPY002 - the global one libraries draw from
        self._pending = None
