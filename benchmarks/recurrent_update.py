"""A recurrent PPO update with guidedog's SequenceLSTMModule against TorchRL's LSTMModule, in one run.

    python benchmarks/recurrent_update.py [--recipe recipes/ppo_map_free.py] [--batches 2] [--rounds 3]
        [--set key=value ...]

Builds the library's recurrent PPO on a recipe's defaults (then ``--set``), collects ``--batches`` batches in its
world (the last one is timed: by then episodes end inside the batch's rows, as they do all through training),
and times the whole ``RecurrentOnPolicyUpdater.update`` (GAE, then every epoch's minibatch steps) with each LSTM
in turns for ``--rounds`` rounds, so both see the same machine. Each way has its own copy of the parts (weights,
Adam) and starts every round from the same weights, so both do the same maths on the same batch; the two
differ only in which module runs the LSTM over the rows (docs/generalisation.md, "Recurrent update speed").
Prints the rows that hold an episode start after their first step, seconds per update of each way, their
ratio, the frames/s of the update alone, and the largest difference between the two copies' weights after one
update (float rounding only).
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from ppo_update import recipe_defaults  # noqa: E402  (benchmarks/ppo_update.py, this script's folder)
from torchrl.modules import LSTMModule  # noqa: E402

from guidedog.algorithms import get_algorithm  # noqa: E402
from guidedog.collectors import make_collector  # noqa: E402
from guidedog.config import apply_overrides  # noqa: E402
from guidedog.envs import resolve_layout  # noqa: E402
from guidedog.modules.recurrent import lstm_of  # noqa: E402
from guidedog.modules.sequence_lstm import SequenceLSTMModule  # noqa: E402
from guidedog.training.envs import build_env  # noqa: E402
from guidedog.training.updaters import RecurrentOnPolicyUpdater  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default="recipes/ppo_map_free.py")
    parser.add_argument("--batches", type=int, default=2, help="batches collected; the last is timed")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    algo = get_algorithm("ppo")
    cfg = apply_overrides(algo.config_cls(**recipe_defaults(args.recipe)), dict(s.split("=", 1) for s in args.set))
    torch.set_num_threads(max(1, cfg.update_threads))
    env = build_env(cfg, algo, resolve_layout(cfg.layout), cfg.num_envs, cfg.seed, curriculum=False, training=True)
    parts = algo.build(cfg, env)
    if not parts.recurrent or not isinstance(lstm_of(parts.modules["actor_critic"]), SequenceLSTMModule):
        parser.error("this config's PPO is not recurrent (recurrent=lstm)")
    collector = make_collector(env, parts.policy, frames_per_batch=cfg.frames_per_batch,
                               total_frames=cfg.frames_per_batch * args.batches)
    batches = iter(collector)
    for _ in range(args.batches):
        batch = next(batches)
    collector.shutdown()
    restarts = int(batch["is_init"].reshape(*batch.shape)[..., 1:].any(-1).sum())
    print(f"{args.recipe}: batch {list(batch.shape)}, {restarts} of {batch.shape[0]} rows hold an episode start "
          f"after their first step; {cfg.epochs} epochs of {max(1, cfg.minibatch_size // batch.shape[-1])}-row "
          f"minibatches, {torch.get_num_threads()} torch threads")
    ways = {"SequenceLSTMModule (guidedog)": copy.deepcopy(parts), "LSTMModule (TorchRL, pad)": copy.deepcopy(parts)}
    lstm_of(ways["LSTMModule (TorchRL, pad)"].modules["actor_critic"]).__class__ = LSTMModule
    start_weights = {name: copy.deepcopy(p.modules["actor_critic"].state_dict()) for name, p in ways.items()}
    start_adam = {name: copy.deepcopy(p.optimizer.state_dict()) for name, p in ways.items()}
    seconds = dict.fromkeys(ways, 0.0)
    for _ in range(args.rounds):
        for name, way in ways.items():
            way.modules["actor_critic"].load_state_dict(start_weights[name])
            way.optimizer.load_state_dict(start_adam[name])
            torch.manual_seed(1)  # the same minibatch order for both
            start = time.perf_counter()
            RecurrentOnPolicyUpdater(way).update(batch.clone(), 0)
            seconds[name] += time.perf_counter() - start
    for name, total in seconds.items():
        per = total / args.rounds
        print(f"{name:<32} {per:6.2f} s an update ({batch.numel() / per:6.0f} frames/s of update alone)")
    ours, theirs = seconds.values()
    print(f"ratio (guidedog / TorchRL): {ours / theirs:.2f}")
    a, b = (w.modules["actor_critic"] for w in ways.values())
    drift = max(float((p - q).detach().abs().max()) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    print(f"largest weight difference after one update each: {drift:.2e}")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
