"""Training: one loop (:class:`Trainer`) with hooks, one updater per algorithm family, evaluation, checkpoints
and run folders.

>>> from guidedog.training import train
>>> summary = train("ppo", layout="simple", total_frames=20_000)
"""

from __future__ import annotations

from guidedog.algorithms import get_algorithm
from guidedog.config import help_text, parse_overrides
from guidedog.errors import one_line_errors
from guidedog.training.hooks import Hook
from guidedog.training.run import assemble, make_trainer, open_folder, resolve_config, run_config, train
from guidedog.training.trainer import Trainer


def config_from_cli(defaults, argv: list[str]):
    """A recipe's config: ``defaults`` with the command line's ``key=value`` overrides, or for ``resume=FOLDER``
    the saved run's config (only budget keys may change); ``--help`` lists the keys; errors are one line."""
    if any(a in ("-h", "--help", "help") for a in argv):
        print(help_text(defaults))
        raise SystemExit(0)
    with one_line_errors():
        return resolve_config(get_algorithm(defaults.algorithm), defaults, parse_overrides(argv))


def train_from_cli(defaults, argv: list[str], hooks=()) -> dict:
    """Entry point of a recipe: its ``defaults`` config with the command line's ``key=value`` overrides
    (``--help`` lists every key); every user error is one line."""
    if any(a in ("-h", "--help", "help") for a in argv):
        print(help_text(defaults))
        raise SystemExit(0)
    with one_line_errors():
        return run_config(get_algorithm(defaults.algorithm), defaults, parse_overrides(argv), hooks)


__all__ = ["Hook", "Trainer", "assemble", "config_from_cli", "make_trainer", "open_folder", "resolve_config",
           "run_config", "train", "train_from_cli"]
