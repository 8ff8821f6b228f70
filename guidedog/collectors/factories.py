"""Collector and replay-buffer factories: TorchRL's classes with the defaults this project relies on.

Why a factory rather than calling TorchRL directly: one call picks the single-process :class:`Collector` or the
multi-process :class:`MultiSyncCollector` from ``num_workers`` (or, ``collector="ray"``, TorchRL's
:class:`~torchrl.collectors.distributed.RayCollector` with ``num_collectors`` Ray actors), fixes the defaults every
recipe wants (flat batches, no trajectory splitting, seeded workers) and turns the easy mistakes (an env
*instance* handed to several processes) into clear errors. Anything else TorchRL accepts passes through
``**kwargs``. Ray is imported only for ``collector="ray"``.
"""

from __future__ import annotations

import os
import sys
import warnings
from collections.abc import Callable, Sequence
from typing import Any

from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import BaseCollector, Collector, MultiSyncCollector
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.data.replay_buffers import Sampler
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType
from torchrl.weight_update import SharedMemWeightSyncScheme

__all__ = ["COLLECTORS", "make_collector", "make_replay_buffer"]

COLLECTORS = ("local", "ray")


def make_collector(
    create_env_fn: Callable[[], EnvBase] | EnvBase | Sequence[Callable[[], EnvBase]],
    policy: Callable[[TensorDictBase], TensorDictBase] | None,
    frames_per_batch: int,
    total_frames: int = -1,
    num_workers: int = 1,
    device: Any = "cpu",
    init_random_frames: int = 0,
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    *,
    seed: int | None = None,
    split_trajs: bool = False,
    collector: str = "local",
    num_collectors: int = 1,
    **kwargs: Any,
) -> BaseCollector:
    """A TorchRL collector: :class:`Collector` in this process if ``num_workers == 1``, else a
    :class:`MultiSyncCollector` with ``num_workers`` processes, each building its own env.

    Args:
        create_env_fn: a picklable callable returning the env (e.g. ``functools.partial(make_env, "simple",
            16)``). With one worker an env instance is accepted too; with several each process must build its
            own, so an instance is rejected. A sequence gives one constructor per worker (``num_workers`` is then
            its length).
        policy: a TensorDict module / callable; ``None`` makes TorchRL use a random policy over the action spec.
        frames_per_batch: frames per yielded batch over all workers and sub-envs. TorchRL rounds it up to a
            multiple of the env batch size (and splits it evenly over the workers), so a batched env ``[N]``
            yields ``[N, T]`` with ``T = ceil(frames_per_batch / N)`` (time last, named "time") and several
            workers yield ``[num_workers, N, T]`` (``cat_results="stack"``, pass ``cat_results=0`` for
            ``[num_workers * N, T]``).
        total_frames: frames over the collector's life; ``-1`` = endless (the training loop decides when to stop).
        device: where env, policy and the stored batch live.
        init_random_frames: frames collected with a random policy before ``policy`` is used (warm-up for
            off-policy replay); rounded up to a multiple of ``frames_per_batch``.
        exploration_type: TorchRL exploration mode during collection; RANDOM samples actions (needed for
            ε-greedy and stochastic PPO policies), evaluation loops use DETERMINISTIC.
        seed: if given, ``collector.set_seed(seed)``: TorchRL seeds each worker's env with a different seed
            derived from it, so the workers do not collect the same episodes.
        split_trajs: False (the default) keeps the flat ``[..., T]`` batch: cheaper, what GAE and replay
            buffers expect, and episode boundaries stay readable from ("next", "done").
        collector: ``"local"`` (the above) or ``"ray"``: a :class:`~torchrl.collectors.distributed.RayCollector`
            of ``num_collectors`` Ray actors (1 CPU each), each building its own env from ``create_env_fn`` and
            running a :class:`Collector` with a copy of ``policy``; batches are ``[num_collectors, N, T]``
            (``frames_per_batch`` split evenly over them, each share rounded up to whole env steps). Ray is
            started in this process if it is not running (on this machine, or joining ``RAY_ADDRESS`` or a
            ``ray start`` here) and stays up for later collectors (``ray.shutdown()`` stops it).
            Call ``collector.update_policy_weights_()`` after each update, as with several workers: every actor
            gets the policy's parameters and buffers (the curriculum's reset probability is one).
        **kwargs: passed to the TorchRL class (``max_frames_per_traj``, ``postproc``, ``replay_buffer``,
            ``cat_results``, ``update_at_each_batch``, ``remote_configs`` for Ray, ...).

    Call ``collector.shutdown()`` at the end: it stops the worker processes and closes the env (an env
    instance passed in is closed too: pass ``shutdown(close_env=False)`` to keep it). With several workers, call
    ``collector.update_policy_weights_()`` after each optimisation step so the workers act with the new weights.
    TorchRL uses the "spawn" start method (so ``create_env_fn`` and ``policy`` must be picklable and the
    script needs an ``if __name__ == "__main__":`` guard) and sets each worker to 1 torch thread.
    """
    if collector not in COLLECTORS:
        raise ValueError(f"collector must be one of {' | '.join(COLLECTORS)}, got {collector!r}")
    if collector == "ray":
        if num_workers != 1:
            raise ValueError(f"collector='ray' with num_workers={num_workers}: ask for Ray actors with "
                             "num_collectors (each steps a whole batched env)")
        return _make_ray_collector(create_env_fn, policy, frames_per_batch, total_frames, num_collectors, device,
                                   init_random_frames, exploration_type, seed, split_trajs, kwargs)
    if num_collectors != 1:
        raise ValueError(f"num_collectors={num_collectors} needs collector='ray'")
    if isinstance(create_env_fn, Sequence) and not isinstance(create_env_fn, str | bytes):
        env_fns = list(create_env_fn)
        if not env_fns:
            raise ValueError("create_env_fn is an empty sequence: give at least one env constructor")
        if num_workers not in (1, len(env_fns)):
            raise ValueError(f"num_workers={num_workers} but {len(env_fns)} env constructors were given")
        num_workers = len(env_fns)
    else:
        if not isinstance(num_workers, int) or isinstance(num_workers, bool) or num_workers < 1:
            raise ValueError(f"num_workers must be a positive int, got {num_workers!r}")
        env_fns = [create_env_fn] * num_workers
    if frames_per_batch < 1:
        raise ValueError(f"frames_per_batch must be positive, got {frames_per_batch}")

    common = dict(
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        device=device,
        init_random_frames=init_random_frames,
        exploration_type=exploration_type,
        split_trajs=split_trajs,
        # our policies need no env-side helper transforms (InitTracker is for recurrent ones); saying so
        # silences TorchRL 0.15's FutureWarning and keeps the behaviour fixed when 0.16 changes the default
        auto_register_policy_transforms=False,
    )
    common.update(kwargs)
    if num_workers == 1:
        collector = Collector(env_fns[0], policy, **common)
    else:
        instances = [i for i, fn in enumerate(env_fns) if isinstance(fn, EnvBase)]
        if instances:
            raise TypeError(
                f"num_workers={num_workers} runs one env per process, so create_env_fn must be a picklable "
                "callable that builds the env (e.g. functools.partial(guidedog.envs.make_env, 'simple', 16)), "
                "not an env instance"
            )
        common.setdefault("cat_results", "stack")
        # workers keep their own copy of the weights and see new ones only at update_policy_weights_() (TorchRL
        # 0.16's default): never a mix of two versions mid-batch, and the same behaviour after the upgrade
        if isinstance(policy, nn.Module):
            common.setdefault("weight_sync_schemes", {"policy": SharedMemWeightSyncScheme(atomic=True)})
        collector = MultiSyncCollector(env_fns, policy, **common)
    if seed is not None:
        collector.set_seed(int(seed))
    return collector


def _make_ray_collector(create_env_fn, policy, frames_per_batch: int, total_frames: int, num_collectors: int,
                        device, init_random_frames: int, exploration_type, seed, split_trajs: bool,
                        kwargs: dict) -> BaseCollector:
    """TorchRL's RayCollector in sync mode (every actor collects ``frames_per_batch / num_collectors`` frames of
    the same policy version; the batch stacks them), weight sync set up and pushed once before the first batch."""
    if isinstance(create_env_fn, Sequence) and not isinstance(create_env_fn, str | bytes):
        env_fns = list(create_env_fn)
        if num_collectors not in (1, len(env_fns)):
            raise ValueError(f"num_collectors={num_collectors} but {len(env_fns)} env constructors were given")
    else:
        if not isinstance(num_collectors, int) or isinstance(num_collectors, bool) or num_collectors < 1:
            raise ValueError(f"num_collectors must be a positive int, got {num_collectors!r}")
        env_fns = [create_env_fn] * num_collectors
    if any(isinstance(fn, EnvBase) for fn in env_fns):
        raise TypeError("collector='ray' builds the env inside each Ray actor, so create_env_fn must be a picklable "
                        "callable (e.g. functools.partial(guidedog.envs.make_env, 'simple', 16)), not an env instance")
    if frames_per_batch < 1:
        raise ValueError(f"frames_per_batch must be positive, got {frames_per_batch}")
    frames_per_batch = -(-frames_per_batch // len(env_fns)) * len(env_fns)  # an equal share each (rounded up,
    # as each actor's Collector rounds its share up to whole steps of its env, like MultiSyncCollector's workers)
    from guidedog.collectors.ray_runtime import init_ray

    # a Ray on this machine has enough logical CPUs that every actor is placed (the OS shares the cores)
    init_ray("collector=ray", num_cpus=max(os.cpu_count() or 1, len(env_fns)))
    with warnings.catch_warnings():  # its import announces deprecations inside TorchRL itself: noise to our users
        warnings.filterwarnings("ignore", message=r"Creating \w*WeightUpdater", category=DeprecationWarning)
        from torchrl.collectors.distributed import RayCollector  # imports ray: only here

    kwargs = dict(kwargs)
    collector_kwargs = {"auto_register_policy_transforms": False, **kwargs.pop("collector_kwargs", {})}
    collector = RayCollector(
        env_fns, policy, frames_per_batch=frames_per_batch,
        total_frames=total_frames if total_frames > 0 else sys.maxsize,  # its -1 would collect nothing
        device=device, init_random_frames=init_random_frames, exploration_type=exploration_type,
        split_trajs=split_trajs, collector_class=Collector, collector_kwargs=collector_kwargs, sync=True,
        remote_configs=kwargs.pop("remote_configs", {"num_cpus": 1}), **kwargs)
    if isinstance(policy, nn.Module):
        collector.update_policy_weights_()  # connects the weight sync; the actors start from these weights
    if seed is not None:
        collector.set_seed(int(seed))
    return collector


def make_replay_buffer(
    size: int,
    batch_size: int,
    device: Any = "cpu",
    prefetch: int | None = None,
    *,
    sampler: Sampler | None = None,
    ndim: int = 1,
    **kwargs: Any,
) -> TensorDictReplayBuffer:
    """``TensorDictReplayBuffer(storage=LazyTensorStorage(size), batch_size=batch_size)`` with uniform sampling
    (with replacement) by default.

    The storage allocates on the first ``extend`` (so it adapts to whatever keys the env writes) and indexes
    its first ``ndim`` dimensions: ``extend`` a collector batch flattened to transitions,
    ``rb.extend(batch.reshape(-1))``, so ``size`` counts transitions. ``device`` is where the storage (and the
    samples) live; ``prefetch`` prefetches that many batches in a background thread. ``sampler`` replaces the
    uniform sampler (e.g. ``SamplerWithoutReplacement()`` or a prioritised one); ``**kwargs`` go to
    :class:`TensorDictReplayBuffer` (``transform``, ``pin_memory``, ...).
    """
    if size < 1 or batch_size < 1:
        raise ValueError(f"size and batch_size must be positive, got size={size}, batch_size={batch_size}")
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(int(size), device=device, ndim=ndim),
        sampler=sampler if sampler is not None else RandomSampler(),
        batch_size=int(batch_size),
        prefetch=prefetch,
        **kwargs,
    )
