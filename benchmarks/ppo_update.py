"""PPO's gradient step with the shared trunk run once per minibatch against the two-pass loss, in one run.

    python benchmarks/ppo_update.py [--recipe recipes/ppo_generalise.py] [--steps 64] [--rounds 3]
        [--threads 1 2] [--set key=value ...]

Builds the library's PPO on a recipe's defaults (its ``DEFAULTS`` dict, if it has one, then ``--set``), collects
one batch in its world, computes the advantages, then times ``--steps`` minibatch updates of each way, taking
turns for ``--rounds`` rounds so both see the same machine: the library's (``ClipPPOLoss`` on the heads,
``OnPolicyParts.trunk`` run on the minibatch first) and ``ClipPPOLoss(model.get_policy_operator(),
model.get_value_operator())``, which runs the trunk for the actor and again for the critic. Each way has its own
copy of the weights and its own Adam, so the two take the same steps. Prints ms per gradient step of each, their
ratio, and the largest difference between the two copies' weights after the last round (the same maths: float
rounding only). ``--threads 1 2`` then times the library's step with each torch thread count in turns, on the
same minibatches (what ``update_threads`` buys: the cores the env leaves idle during an update).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import os
import runpy
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from torchrl.objectives import ClipPPOLoss  # noqa: E402

from guidedog.algorithms import get_algorithm  # noqa: E402
from guidedog.collectors import make_collector  # noqa: E402
from guidedog.config import apply_overrides  # noqa: E402
from guidedog.envs import resolve_layout  # noqa: E402
from guidedog.training.envs import build_env  # noqa: E402
from guidedog.training.updaters import OnPolicyUpdater  # noqa: E402


def recipe_defaults(path: str) -> dict:
    """The recipe's ``DEFAULTS`` (its module run without its ``__main__`` block), or {} for a recipe on ppo's own
    defaults."""
    return dict(runpy.run_path(path).get("DEFAULTS", {}))


def two_pass(parts, cfg):
    """A copy of ``parts`` whose loss runs the whole actor and critic (the trunk twice), with its own Adam."""
    model = copy.deepcopy(parts.modules["actor_critic"])
    loss = ClipPPOLoss(model.get_policy_operator(), model.get_value_operator(), clip_epsilon=cfg.clip_epsilon,
                       entropy_coeff=cfg.entropy_coef, critic_coeff=cfg.critic_coef,
                       normalize_advantage=cfg.normalize_advantage)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    return dataclasses.replace(parts, loss=loss, optimizer=optimizer, trunk=None, modules={"actor_critic": model})


def time_threads(parts, minibatches, threads: list[int], rounds: int) -> None:
    """ms per gradient step of ``parts``'s update with each torch thread count, taking turns ``rounds`` times."""
    seconds = dict.fromkeys(threads, 0.0)
    updater, sums = OnPolicyUpdater(parts), {}
    for _ in range(rounds):
        for n in threads:
            torch.set_num_threads(n)
            start = time.perf_counter()
            for minibatch in minibatches:
                updater._minibatch(minibatch, sums)
            seconds[n] += time.perf_counter() - start
    torch.set_num_threads(1)
    steps = len(minibatches) * rounds
    for n, total in seconds.items():
        print(f"{f'trunk once, {n} torch threads':<48} {1000 * total / steps:7.1f} ms a gradient step "
              f"({total / seconds[threads[0]]:.2f} of {threads[0]} thread{'s' if threads[0] > 1 else ''})")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default="recipes/ppo_generalise.py")
    parser.add_argument("--steps", type=int, default=64, help="gradient steps a round, each way")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", nargs="*", type=int, default=[], help="torch thread counts to time in turns")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    algo = get_algorithm("ppo")
    cfg = apply_overrides(algo.config_cls(**recipe_defaults(args.recipe)), dict(s.split("=", 1) for s in args.set))
    layout = resolve_layout(cfg.layout)
    env = build_env(cfg, algo, layout, cfg.num_envs, cfg.seed, curriculum=False, training=True)
    once = algo.build(cfg, env)
    if once.trunk is None:
        parser.error("this config's PPO has no trunk to run once")
    twice = two_pass(once, cfg)
    collector = make_collector(env, once.policy, frames_per_batch=cfg.frames_per_batch,
                               total_frames=cfg.frames_per_batch)
    batch = next(iter(collector)).reshape(-1)
    collector.shutdown()
    with torch.no_grad():
        once.advantage(batch)
    print(f"{args.recipe}: {cfg.frames_per_batch}-frame batch, minibatch {cfg.minibatch_size}, trunk "
          f"{list(cfg.shared)}, heads {list(cfg.actor_hidden)} / {list(cfg.critic_hidden)}, "
          f"{sum(p.numel() for p in once.trunk.parameters())} of "
          f"{sum(p.numel() for p in once.modules['actor_critic'].parameters())} parameters in the trunk")
    seconds = {"trunk once (the library's)": 0.0, "trunk twice (ClipPPOLoss on actor and critic)": 0.0}
    ways = dict(zip(seconds, (once, twice), strict=True))
    minibatches = [batch[torch.randperm(batch.numel())[:cfg.minibatch_size]] for _ in range(args.steps)]
    for _ in range(args.rounds):
        for name, parts in ways.items():
            updater, sums = OnPolicyUpdater(parts), {}
            start = time.perf_counter()
            for minibatch in minibatches:
                updater._minibatch(minibatch, sums)
            seconds[name] += time.perf_counter() - start
    steps = args.steps * args.rounds
    for name, total in seconds.items():
        print(f"{name:<48} {1000 * total / steps:7.1f} ms a gradient step")
    a, b = seconds.values()
    print(f"ratio (once / twice): {a / b:.2f}")
    drift = max(float((p - q).detach().abs().max()) for p, q in zip(once.modules["actor_critic"].parameters(),
                                                           twice.modules["actor_critic"].parameters(), strict=True))
    print(f"largest weight difference after {steps} steps each: {drift:.2e}")
    if args.threads:
        time_threads(once, minibatches, args.threads, args.rounds)
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
