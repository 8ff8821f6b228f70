"""benchmarks/learning.py: the final-policy results table (trains, evaluates last.pt and best.pt, checks targets)."""

import json
import runpy

import pytest
from scripts import ROOT  # tests/scripts.py


@pytest.fixture(scope="module")
def bench():
    return runpy.run_path(str(ROOT / "benchmarks" / "learning.py"))


def _row(success, free=None):
    return {"success": success, "collision_free": success if free is None else free}


def test_targets_are_checked_on_every_seed(bench):
    verdict = bench["verdict"]
    assert verdict("ppo", "simple", {0: _row(1.0), 1: _row(0.99, 0.95)}, None) == ">= 95% / 90%: met on 2 seeds"
    missed = verdict("ppo", "simple", {0: _row(1.0), 1: _row(1.0, 0.5), 2: _row(0.0)}, None)
    assert missed.startswith(">= 95% / 90%: missed on seeds 1 (100% / 50%), 2 (0% / 0%)")
    assert verdict("q", "dynamic", {0: _row(0.81, 0.0)}, None) == ">= 80%: met on 1 seeds"  # collision-free: report
    assert verdict("hybrid_q", "dynamic", {0: _row(0.9), 1: _row(0.7)}, {0: _row(0.8), 1: _row(0.75)}) == \
        "missed on seeds 1"
    assert verdict("hybrid_q", "simple", {0: _row(0.9)}, None) == "needs q's runs"
    assert verdict("ppo", "my_maze", {0: _row(0.1)}, None) == "report"


def test_the_benchmark_trains_evaluates_the_final_policy_and_resumes(bench, tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(ROOT))  # the study's processes import this checkout
    out = tmp_path / "learning"
    args = ["algorithms=[q,hybrid_q]", "layouts=[simple]", "seeds=1", "total_frames=64", "episodes=2",
            f"out={out}", "overrides=[num_envs=2,time_limit=8,eval_episodes=1,eval_every=32,media=false]"]
    bench["main"](args)
    text = (out / "learning.md").read_text()
    assert "| q | simple | 1 |" in text and "| hybrid_q | simple | 1 |" in text
    assert ">= 90% / 85%: missed on seeds 0 (0% / 0%)" in text  # 64 frames do not solve a maze
    table = json.loads((out / "learning.json").read_text())
    row = table["q/simple"]["0"]
    assert row["frames"] == 64 and row["success"] == 0.0 and len(row["evaluations"]) >= 2
    final = json.loads((out / "q_simple_s0" / "eval" / "simple_last_s20000.json").read_text())
    assert final["checkpoint"] == "last" and final["episodes"] == 2 and final["frames"] == 64
    assert (out / "q_simple_s0" / "eval" / "simple_best_s20000.json").is_file()
    stamp = (out / "q_simple_s0" / "eval" / "simple_last_s20000.json").stat().st_mtime_ns
    bench["main"]([*args, "train=false"])  # the evaluations are read back, not rerun
    assert (out / "q_simple_s0" / "eval" / "simple_last_s20000.json").stat().st_mtime_ns == stamp
    bench["main"]([a for a in args if not a.startswith("episodes=")] + ["episodes=3", "train=false"])  # evaluated
    assert json.loads((out / "q_simple_s0" / "eval" / "simple_last_s20000.json").read_text())["episodes"] == 3


def test_an_evaluation_on_the_fast_body_is_read_back_too(bench, tmp_path):
    from guidedog.training import train

    run = tmp_path / "run"
    train("q", layout="simple", body="fast", eval_body="same", total_frames=32, num_envs=2, time_limit=8,
          eval_every=0, eval_episodes=1, progress=False, media=False, run_dir=str(run))
    first = bench["evaluation"](run, "last", 2)
    path = run / "eval" / "simple_fast_last_s20000.json"
    stamp = path.stat().st_mtime_ns
    again = bench["evaluation"](run, "last", 2)
    assert path.stat().st_mtime_ns == stamp and again["body"] == first["body"] == "fast"
