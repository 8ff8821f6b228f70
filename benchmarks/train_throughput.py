"""Training throughput of each algorithm next to the env-only rate and Stable-Baselines3 PPO, in one run.

    python benchmarks/train_throughput.py [--layout dynamic] [--num-envs 16] [--frames 8192] [--soak 40000]
        [--body fast] [--algorithms ppo] [--set frames_per_batch=8192 minibatch_size=1024]

Prints frames/s of q, dqn and ppo training on their recipe defaults (evaluation time excluded), the env-only
rate (random actions through the same transforms and collector), Stable-Baselines3 PPO with the same network
sizes on the gymnasium adapter (16 envs in a DummyVecEnv, as an SB3 user would; skipped if SB3 is missing:
``pip install -e .[bench]``), the ratios, and the resident memory over a longer PPO run (flat = no leak).
``--body fast`` measures the fast body (issue 14's target: PPO >= 60% of its env-only rate); ``--set`` applies
config overrides (``key=value``) to every algorithm measured, e.g. the larger batches the fast body wants.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch
from torchrl.envs.utils import RandomPolicy

from guidedog.algorithms import get_algorithm
from guidedog.collectors import make_collector
from guidedog.config import apply_overrides
from guidedog.envs import resolve_layout
from guidedog.training import Hook, make_trainer
from guidedog.training.envs import build_env


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


OVERRIDES: dict[str, str] = {}  # --body and --set: applied to every config this benchmark builds


def config(name: str, layout: str, num_envs: int, frames: int, run_dir: str):
    cfg = get_algorithm(name).default_config(layout=layout, num_envs=num_envs, total_frames=frames, eval_every=0,
                                             eval_episodes=1, time_limit=600, progress=False, media=False,
                                             run_dir=run_dir)
    return apply_overrides(cfg, OVERRIDES)


class Clock(Hook):
    """The loop's wall time (first batch to last update) and, with ``sample``, a call after every update."""

    name = "bench_clock"

    def __init__(self, sample=None):
        self.sample, self.t0, self.t1 = sample, 0.0, 0.0

    def on_start(self, trainer) -> None:
        self.t0 = time.time()

    def on_update(self, trainer) -> None:
        self.t1 = time.time()
        if self.sample is not None:
            self.sample(trainer)


def train_rate(name: str, layout: str, num_envs: int, frames: int, sample=None) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        algo = get_algorithm(name)
        clock = Clock(sample)
        trainer, folder = make_trainer(config(name, layout, num_envs, frames, f"{tmp}/run"), algo, [clock])
        try:
            trainer.fit()
        finally:
            folder.unlock()
        elapsed = clock.t1 - clock.t0 - trainer.hook_named("evaluation").seconds
        return trainer.frames / elapsed


def env_only_rate(layout: str, num_envs: int, frames: int) -> float:
    algo = get_algorithm("ppo")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = config("ppo", layout, num_envs, frames, tmp)
        env = build_env(cfg, algo, resolve_layout(layout), num_envs, cfg.seed, curriculum=False, training=True)
        collector = make_collector(env, RandomPolicy(env.action_spec), frames_per_batch=2048, total_frames=frames)
        t0, n = time.time(), 0
        for batch in collector:
            n += batch.numel()
        collector.shutdown()
        return n / (time.time() - t0)


def sb3_rate(layout: str, num_envs: int, frames: int) -> float | None:
    try:  # optional (pip install -e .[bench]): imported only here, so the rest runs without it
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_vec_env
    except ImportError:
        return None
    cfg = get_algorithm("ppo").default_config()
    vec = make_vec_env(f"GuideDog/{layout.capitalize()}-v0", n_envs=num_envs, seed=0)
    arch = [*cfg.shared, *cfg.actor_hidden]  # SB3 has no shared trunk: same depth and widths per head
    model = PPO("MlpPolicy", vec, n_steps=cfg.frames_per_batch // num_envs, batch_size=cfg.minibatch_size,
                n_epochs=cfg.epochs, learning_rate=cfg.lr, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda,
                ent_coef=cfg.entropy_coef, policy_kwargs={"net_arch": {"pi": arch, "vf": arch}}, device="cpu",
                verbose=0, seed=0)
    t0 = time.time()
    model.learn(total_timesteps=frames)
    return frames / (time.time() - t0)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layout", default="dynamic")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--frames", type=int, default=8192)
    parser.add_argument("--soak", type=int, default=40_000, help="frames of the memory run (0: skip)")
    parser.add_argument("--body", default="quadruped", choices=("quadruped", "fast"))
    parser.add_argument("--algorithms", nargs="+", default=["q", "dqn", "ppo"])
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides")
    parser.add_argument("--no-sb3", action="store_true", help="skip Stable-Baselines3")
    args = parser.parse_args()
    OVERRIDES.update(body=args.body, **dict(item.split("=", 1) for item in args.set))
    torch.set_num_threads(1)
    n, frames = args.num_envs, args.frames
    print(f"layout={args.layout} num_envs={n} frames={frames} cores={os.cpu_count()} body={args.body} "
          f"overrides={args.set}")
    env_rate = env_only_rate(args.layout, n, frames)
    print(f"{'env only (random actions, same transforms + collector)':<58} {env_rate:8.0f} frames/s")
    rates = {}
    for name in args.algorithms:
        rates[name] = train_rate(name, args.layout, n, frames)
        print(f"{name + ' training (recipe defaults, eval excluded)':<58} {rates[name]:8.0f} frames/s "
              f"({rates[name] / env_rate:.0%} of env only)", flush=True)
    sb3 = None if args.no_sb3 or args.body != "quadruped" else sb3_rate(args.layout, n, frames)
    if "ppo" not in rates:
        return
    if sb3 is None:
        print("stable-baselines3: skipped" if args.no_sb3 or args.body != "quadruped"
              else "stable-baselines3 not installed: pip install -e .[bench]")
    else:
        print(f"{'Stable-Baselines3 PPO, same sizes, DummyVecEnv of gym envs':<58} {sb3:8.0f} frames/s")
        print(f"guidedog PPO / SB3 PPO: {rates['ppo'] / sb3:.2f}x")
    share = 0.85 if args.body == "quadruped" else 0.60
    print(f"targets: PPO >= {share:.0%} of env only ({rates['ppo'] / env_rate:.0%}); PPO >= 2x SB3 PPO"
          + ("" if sb3 is None else f" ({rates['ppo'] / sb3:.2f}x)"))
    if args.soak:
        samples = []
        train_rate("ppo", args.layout, n, args.soak, sample=lambda trainer: samples.append((trainer.frames, rss_mb())))
        mem = np.array(samples)
        half = len(mem) // 2
        print(f"memory over a {args.soak}-frame PPO run: {mem[0, 1]:.0f} MB after the first batch, "
              f"{mem[half, 1]:.0f} MB at {mem[half, 0]:.0f} frames, {mem[-1, 1]:.0f} MB at the end "
              f"(second-half growth {mem[-1, 1] - mem[half, 1]:+.1f} MB)")


if __name__ == "__main__":
    main()
