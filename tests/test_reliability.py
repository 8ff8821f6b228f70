"""Runs that survive: SIGKILL at random moments then resume, and faults inside a run."""

import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def load_benchmark(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_two_kills_and_resumes_end_as_the_unbroken_run(tmp_path):
    crash = load_benchmark("crash")
    result = crash.crash_test("dqn", kills=2, frames=256, rng=np.random.default_rng(3), root=tmp_path)
    assert result["problems"] == [] and result["kills_survived"] == 2
    assert result["unbroken"] and result["records_equal"] and result["evaluations_equal"] and result["weights_equal"]
