"""What two runs that computed the same must agree on, and a hook that stops a run part-way: shared by the tests
of resume (tests/test_training.py) and of the study's resume (tests/test_study.py)."""

import csv

import torch

from guidedog.training import Hook
from guidedog.training.checkpoint import load_checkpoint


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def timeless_rows(path):
    """A records file's rows without their wall_seconds: what two runs that computed the same must agree on."""
    return [{k: v for k, v in r.items() if k != "wall_seconds"} for r in rows(path)]


def assert_same_modules(run_a, run_b):
    """The two runs' last checkpoints hold the same modules, every tensor bit for bit."""
    a, b = (load_checkpoint(run)["modules"] for run in (run_a, run_b))
    assert a.keys() == b.keys()
    for module, weights in a.items():
        for key, value in weights.items():
            if torch.is_tensor(value):
                assert torch.equal(value, b[module][key]), (module, key)


class StopAt(Hook):
    """Ends the run (checkpoint and summary written, as at any end) once it has ``frames`` frames."""

    name = "stop_at_frames"

    def __init__(self, frames):
        self.frames = frames

    def on_update(self, trainer):
        if trainer.frames >= self.frames:
            trainer.stop(f"{self.frames} frames")
