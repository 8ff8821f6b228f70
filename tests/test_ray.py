"""Ray (the optional extra): the study's Ray backend against the local one, a killed Ray worker's run resumed from
its checkpoint, collection on TorchRL's RayCollector (weights and the curriculum's buffer reach every actor), and
the one-line errors. Training with collector=ray end to end (curriculum starts in every actor): the test of
docs/scale.md. Without Ray installed the Ray tests are skipped."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from run_checks import timeless_rows  # tests/run_checks.py
from scripts import ROOT  # tests/scripts.py
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import ExplorationType

from guidedog.algorithms import get_algorithm
from guidedog.analysis.ray_backend import execute_ray
from guidedog.analysis.study import StudyConfig, plan, run_study
from guidedog.collectors import make_collector
from guidedog.config import ConfigError, RunConfig
from guidedog.envs import resolve_layout
from guidedog.training.envs import build_env
from guidedog.training.hooks import EndOnSwitch, ResetProbability

HAS_RAY = __import__("importlib").util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAS_RAY, reason="Ray is not installed (pip install -e .[ray])")
TINY = ["num_envs=4", "time_limit=10", "eval_episodes=1", "media=false"]


@pytest.fixture(scope="module")
def local_ray():
    import ray

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="warning")
    yield ray
    ray.shutdown()


def _children_of_study(run_dir: Path) -> list[int]:
    """Pids of the training processes (``_child``) working in ``run_dir``."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if "import _child" in cmdline and str(run_dir) in cmdline:
            pids.append(int(proc.name))
    return pids


def _parent(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def _last_frames(path: Path) -> int:
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return 0
    return int(lines[-1].split(",")[4]) if len(lines) > 1 and lines[-1].count(",") > 4 else 0


# ---------------------------------------------------------------------------------------------------- the study
@needs_ray
def test_study_on_ray_equals_local_and_a_killed_worker_resumes_from_its_checkpoint(tmp_path):
    """2 algorithms x 2 seeds, locally and on Ray (started by the study: 2 CPUs): the same records, statistics
    and report. On Ray, the worker running q_simple_s0 is SIGKILLed after the run's first checkpoint; Ray retries
    the task, which resumes the run from that checkpoint, so the run still equals the local one (exact resume)
    and the frames lost are counted."""
    import ray

    ray.shutdown()  # the study starts its own (a no-op unless a test before this one connected)
    grid = dict(algorithms=["q", "dqn"], layouts=["simple"], seeds=2, total_frames=0, workers=2, formats=["png"],
                bootstrap=100, overrides=[*TINY, "q.num_envs=8", "q.replay_size=0", "q.total_frames=640",
                                          "q.eval_every=160", "dqn.total_frames=64"])
    local = run_study(StudyConfig(**grid, out=str(tmp_path / "local")), log=lambda *_: None)
    assert sorted(local["runs"]["ran"]) == ["dqn_simple_s0", "dqn_simple_s1", "q_simple_s0", "q_simple_s1"]

    out = tmp_path / "ray"
    victim = out / "q_simple_s0"
    result: dict = {}
    cfg = StudyConfig(**grid, out=str(out), backend="ray", max_retries=2)
    study = threading.Thread(target=lambda: result.update(run_study(cfg, log=lambda *_: None)))
    study.start()
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and study.is_alive() and time.monotonic() < deadline:
        if (victim / "checkpoints" / "last.pt").exists() and _last_frames(victim / "episodes.csv") > 160:
            children = _children_of_study(victim)
            if children:
                killed = _parent(children[0])  # the Ray worker that runs the task
                assert killed != os.getpid()
                os.kill(killed, signal.SIGKILL)
        time.sleep(0.05)
    study.join(180)
    assert killed is not None, "the run ended before it could be killed"
    runs = result["runs"]
    assert sorted(runs["ran"]) == sorted(local["runs"]["ran"]) and not runs["failed"]
    [resumed] = runs["resumed"]
    assert resumed["name"] == "q_simple_s0" and resumed["checkpoint_frames"] in (160, 320, 480)
    assert 0 < resumed["lost_frames"] <= 480
    print(f"killed worker: resumed from {resumed['checkpoint_frames']} frames, {resumed['lost_frames']} recorded "
          "frames lost")
    assert (victim / "retries.txt").exists() and "retry on" in (victim / "train.log").read_text()

    for name in local["runs"]["ran"]:  # per-run records equal (wall time aside), so are the statistics
        for records in ("episodes.csv", "evaluations.csv"):
            assert timeless_rows(out / name / records) == timeless_rows(tmp_path / "local" / name / records), \
                (name, records)
    assert json.loads((out / "statistics.json").read_text()) == \
        json.loads((tmp_path / "local" / "statistics.json").read_text())
    assert (out / "report.md").exists() and (out / "report.html").exists()
    saved = json.loads((out / "study.json").read_text())
    assert saved["config"]["backend"] == "ray" and "backend=ray" in saved["reproduce"]

    assert not ray.is_initialized()  # the study stopped the Ray it started
    again = execute_ray(plan(cfg), cfg, log=lambda *_: None)  # finished runs are skipped on Ray too
    assert sorted(again["skipped"]) == sorted(local["runs"]["ran"]) and not again["ran"]


# ---------------------------------------------------------------------------------------------------- collection
def _set_greedy_action(qnet: torch.nn.Module, action: int) -> None:
    """Zero every weight of the Q-network and make ``action``'s output bias the largest: argmax is ``action``."""
    with torch.no_grad():
        for p in qnet.parameters():
            p.zero_()
        last = [m for m in qnet.modules() if isinstance(m, torch.nn.Linear)][-1]
        last.bias[action] = 1.0


@needs_ray
def test_ray_collector_pushes_weights_and_scheduled_inputs_to_every_actor(local_ray):
    """TorchRL issue #3587's check: zero the policy's weights (here: greedy action fixed by the last bias) and
    every Ray actor's next batch acts accordingly; the scheduled inputs (the curriculum's reset probability and
    end_on_from's switch, buffers of the policy) arrive too."""
    algorithm = get_algorithm("dqn")
    cfg = algorithm.default_config()
    cfg = dataclasses.replace(cfg, num_envs=2, time_limit=5)
    world = functools.partial(build_env, cfg, algorithm, resolve_layout("simple"), 2, 0, True, training=True)
    env = world()
    parts = algorithm.build(cfg, env)
    env.close()
    reset_probability, switch = ResetProbability(0.0), EndOnSwitch(False)
    policy = TensorDictSequential(switch, reset_probability, parts.greedy)
    qnet = parts.greedy[0]
    collector = make_collector(world, policy, frames_per_batch=16, collector="ray", num_collectors=2,
                               exploration_type=ExplorationType.DETERMINISTIC)
    try:
        batches = iter(collector)
        for action, probability, active in ((1, 0.25, True), (2, 0.75, False)):
            _set_greedy_action(qnet, action)
            reset_probability.set(probability)
            switch.set(active)
            collector.update_policy_weights_()
            batch = next(batches)
            assert batch.shape[:2] == (2, 2) and batch.numel() == 16  # [actors, robots, time]
            for actor in range(2):
                assert (batch[actor]["action"] == action).all(), (actor, batch[actor]["action"])
                assert torch.allclose(batch[actor]["reset_probability"], torch.tensor(probability))
                assert (batch[actor]["end_on_active"] == active).all()
    finally:
        collector.shutdown()


# ---------------------------------------------------------------------------------------------------- errors
def _python(code: str, cwd: Path = ROOT, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(ROOT), **env})


BLOCK_RAY = "import sys; sys.modules['ray'] = None\n"  # `import ray` fails as if it were not installed


def test_without_ray_the_local_paths_work_and_ray_asks_for_the_extra(tmp_path):
    code = BLOCK_RAY + f"""
import runpy
from guidedog.errors import one_line_errors
import guidedog.analysis.study, guidedog.training, guidedog.collectors, guidedog.cli  # no Ray needed
from guidedog.training import train
for overrides in (dict(collector="ray"),):
    try:
        with one_line_errors():
            train("q", layout="simple", num_envs=2, total_frames=4, eval_episodes=1, progress=False, media=False,
                  run_dir={str(tmp_path / 'run')!r}, **overrides)
    except SystemExit as e:
        print(e)
sys.argv = ["compare.py", "backend=ray", "algorithms=[q]", "layouts=[simple]", "seeds=1", "out={tmp_path / 's'}"]
runpy.run_path("recipes/compare.py", run_name="__main__")
"""
    done = _python(code)
    assert done.returncode == 1, done.stderr
    lines = [ln for ln in (done.stdout + done.stderr).splitlines() if ln.startswith("error:")]
    assert lines == ["error: collector=ray needs Ray, which is not installed: pip install -e .[ray]",
                     "error: backend=ray needs Ray, which is not installed: pip install -e .[ray]"], done.stderr
    assert not (tmp_path / "s").exists()  # nothing written before the error


def test_a_ray_task_worker_imports_no_torch():
    """The module a Ray worker imports to run a study task only launches the run's process: no torch (seconds of
    import and memory per worker)."""
    done = _python("import sys, guidedog.analysis.ray_backend\nassert 'torch' not in sys.modules, 'torch'\n"
                   "assert 'ray' not in sys.modules, 'ray'\n")
    assert done.returncode == 0, done.stderr


def test_a_local_ray_py_shadowing_the_package_is_named(tmp_path):
    (tmp_path / "ray.py").write_text("x = 1\n")
    done = _python("from guidedog.errors import one_line_errors, require_ray\n"
                   "with one_line_errors():\n    require_ray('backend=ray')\n", cwd=tmp_path)
    assert done.returncode == 1
    assert f"error: backend=ray: {tmp_path / 'ray.py'} shadows the ray package; rename that file" in done.stderr
    assert not [p for p in ROOT.rglob("ray.py") if ".venv" not in p.parts], "a module named ray.py shadows Ray"


def test_bad_backend_address_and_collector_settings_are_one_line_errors(tmp_path):
    from guidedog.analysis.ray_backend import check_address

    for bad in ("localhost", "ray:/x:1", "http://host:80", "host:99999", "ray://:80"):
        with pytest.raises(ConfigError, match="expected auto, ray://HOST:PORT"):
            check_address(bad)
    with pytest.raises(ConfigError, match="cannot reach the Ray cluster"):
        check_address("127.0.0.1:1")  # nothing listens on port 1 of this machine: refused at once
    assert check_address("auto") == "auto" and check_address("") == ""
    with pytest.raises(ConfigError, match="expected one of local | ray, got 'rya'; did you mean ray"):
        StudyConfig(backend="rya")
    with pytest.raises(ConfigError, match="'cpus_per_run': must be >= 1"):
        StudyConfig(cpus_per_run=0)
    with pytest.raises(ConfigError, match="num_collectors"):
        RunConfig(collector="ray", num_workers=2)
    with pytest.raises(ConfigError, match="needs collector=ray"):
        RunConfig(num_collectors=2)
    with pytest.raises(ValueError, match="collector must be one of local | ray"):
        make_collector(lambda: None, None, frames_per_batch=4, collector="spark")
    if HAS_RAY:  # the study: an error before anything is written
        with pytest.raises(ConfigError, match="address='nowhere': expected auto"):
            run_study(StudyConfig(backend="ray", address="nowhere", algorithms=["q"], seeds=1,
                                  out=str(tmp_path / "s")), log=lambda *_: None)
        assert not (tmp_path / "s").exists()
