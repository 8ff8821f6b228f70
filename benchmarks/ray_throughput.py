"""Collection frames/s: the local collector against TorchRL's RayCollector with 1 and 2 Ray actors, in one run.

    python benchmarks/ray_throughput.py [--layout dynamic] [--num-envs 16] [--steps 32] [--batches 12]

Every setup steps ``--num-envs`` robots per collector with PPO's (untrained, sampling) policy through PPO's
transforms, ``--steps`` steps per batch and collector, and pushes the policy's weights after every batch as
training does (``update_policy_weights_()``; the local collector needs none). Two batches warm up, then
``--batches`` are timed. Ray's start (``ray.init`` and the actors building their envs) is timed apart: it is paid
once per run. Needs Ray (``pip install -e .[ray]``). On a 2-core machine the driver, the raylet and the actors
share the cores, so expect Ray's one collector to lose to the local one (the batch crosses processes) and two
collectors to gain less than 2x.
"""

from __future__ import annotations

import argparse
import functools
import os
import time

import torch
from torchrl.envs.utils import ExplorationType

from guidedog.algorithms import get_algorithm
from guidedog.collectors import make_collector
from guidedog.collectors.ray_runtime import init_ray
from guidedog.envs import resolve_layout
from guidedog.errors import one_line_errors, require_ray
from guidedog.training.envs import build_env


def setup(layout: str, num_envs: int):
    algorithm = get_algorithm("ppo")
    cfg = algorithm.default_config(layout=layout, num_envs=num_envs)
    world = functools.partial(build_env, cfg, algorithm, resolve_layout(layout), num_envs, 0, False, training=True)
    env = world()
    policy = algorithm.build(cfg, env).policy
    return world, env, policy


def measure(collector, batches: int, warmup: int = 2, push: bool = True) -> tuple[float, int]:
    """Frames/s over ``batches`` timed batches (after ``warmup``) and the frames of one batch."""
    it = iter(collector)
    for _ in range(warmup):
        batch = next(it)
        if push:
            collector.update_policy_weights_()
    frames, t0 = 0, time.perf_counter()
    for _ in range(batches):
        batch = next(it)
        frames += batch.numel()
        if push:
            collector.update_policy_weights_()
    return frames / (time.perf_counter() - t0), batch.numel()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layout", default="dynamic")
    parser.add_argument("--num-envs", type=int, default=16, help="robots per collector")
    parser.add_argument("--steps", type=int, default=32, help="steps per batch and collector")
    parser.add_argument("--batches", type=int, default=12, help="timed batches per setup")
    parser.add_argument("--collectors", type=int, nargs="+", default=[1, 2], help="Ray actor counts to measure")
    args = parser.parse_args()
    ray = require_ray("benchmarks/ray_throughput.py")
    torch.set_num_threads(1)
    world, env, policy = setup(args.layout, args.num_envs)
    fpb = args.num_envs * args.steps
    rows = []
    local = make_collector(env, policy, frames_per_batch=fpb, exploration_type=ExplorationType.RANDOM)
    rate, size = measure(local, args.batches, push=False)
    local.shutdown()
    rows.append(("local Collector (this process)", 1, size, rate, 0.0))
    t0 = time.perf_counter()
    init_ray("benchmarks/ray_throughput.py", num_cpus=max(os.cpu_count() or 1, max(args.collectors)))
    ray_start = time.perf_counter() - t0
    for k in args.collectors:
        t0 = time.perf_counter()
        collector = make_collector(world, policy, frames_per_batch=k * fpb, collector="ray", num_collectors=k,
                                   exploration_type=ExplorationType.RANDOM, seed=0)
        next(iter(collector))  # the actors have built their envs and collected once
        start = time.perf_counter() - t0
        rate, size = measure(collector, args.batches)
        collector.shutdown()
        rows.append((f"RayCollector, {k} actor(s)", k, size, rate, start))
    ray.shutdown()
    print(f"collection on {args.layout}, {args.num_envs} robots per collector, {args.steps} steps per batch and "
          f"collector, {args.batches} timed batches, {os.cpu_count()} CPU core(s); ray.init took {ray_start:.1f} s")
    print(f"{'setup':<32} {'collectors':>10} {'frames/batch':>12} {'frames/s':>9} {'vs local':>9} {'start s':>8}")
    for name, k, size, rate, start in rows:
        print(f"{name:<32} {k:>10} {size:>12} {rate:>9.0f} {rate / rows[0][3]:>8.2f}x {start:>8.1f}")


if __name__ == "__main__":
    with one_line_errors():
        main()
