"""benchmarks/average_snapshots.py: the mean of a run's late snapshots, written as a run folder; bad input refused."""

import json

import pytest
import torch
from scripts import load_benchmark  # tests/scripts.py

from guidedog.training.checkpoint import load_checkpoint, save_checkpoint

average_snapshots = load_benchmark("average_snapshots")


def fake_run(path, frames=(100, 200, 300)):
    (path / "checkpoints").mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"algorithm": "ppo"}))
    for n in frames:
        save_checkpoint(path / "checkpoints" / f"frames_{n}.pt",
                        {"meta": {"algorithm": "ppo"}, "counters": {"frames": n, "episodes": 1}, "optimizers": {},
                         "updater": {}, "hooks": {}, "rng": {},
                         "modules": {"net": {"w": torch.full((2,), float(n)), "steps": torch.tensor(n)}}})
    return path


def test_the_average_is_the_mean_of_the_snapshots_from_the_frame_on(tmp_path):
    run = fake_run(tmp_path / "run")
    assert average_snapshots.main([str(run), "--from-frames", "150"]) == 0
    state = load_checkpoint(tmp_path / "run_avg")
    assert torch.equal(state["modules"]["net"]["w"], torch.full((2,), 250.0))
    assert int(state["modules"]["net"]["steps"]) == 300  # not a float: the last snapshot's
    assert state["counters"]["frames"] == 300
    assert json.loads((tmp_path / "run_avg" / "config.json").read_text()) == {"algorithm": "ppo"}


def test_bad_input_is_one_line_and_replaces_nothing(tmp_path):
    run = fake_run(tmp_path / "run")
    with pytest.raises(SystemExit, match="last snapshot of .* is at 300 frames"):
        average_snapshots.main([str(run), "--from-frames", "301"])
    plain = tmp_path / "plain"
    (plain / "checkpoints").mkdir(parents=True)
    (plain / "config.json").write_text("{}")
    with pytest.raises(SystemExit, match="has no snapshots .* snapshots=true"):
        average_snapshots.main([str(plain), "--from-frames", "0"])
    out = tmp_path / "taken"
    out.mkdir()
    (out / "kept.json").write_text("1")
    with pytest.raises(SystemExit, match="exists"):
        average_snapshots.main([str(run), "--from-frames", "0", "--out", str(out)])
    assert (out / "kept.json").read_text() == "1" and not (out / "checkpoints").exists()
