"""The documentation's code runs as written."""

import csv
import importlib.metadata
import importlib.util
import json
import re
import runpy
import shlex
import socket
import subprocess
import sys
import types
from pathlib import Path

import pytest
import torch

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_compose_example_runs(capsys):
    text = (DOCS / "compose.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    code = code.replace("FRAMES, NUM_ENVS = 2_000, 8", "FRAMES, NUM_ENVS = 512, 4")
    namespace: dict = {}
    exec(compile(code, "docs/compose.md", "exec"), namespace)
    assert namespace["replay"].__len__() == 512
    assert 0.05 <= float(namespace["explore"].eps) < 1.0


# ---------------------------------------------------------------------------------------------------- scale.md
TINY_STUDY = ["total_frames=64", "overrides=[num_envs=4,time_limit=10,eval_episodes=1,media=false]", "formats=[png]",
              "bootstrap=100"]
TINY_PPO = ["layout=simple", "num_envs=2", "frames_per_batch=16", "minibatch_size=16", "epochs=1",
            "total_frames=128", "eval_episodes=1", "eval_every=0", "media=false", "progress=false", "time_limit=8",
            "train_time_limit=2", "curriculum_start=1.0", "curriculum_end=0.0", "curriculum_frames=64",
            "curriculum_cells=free"]
CLUSTER_ONLY = "# needs a cluster"


def _blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", text, re.S)


def _tiny(line: str, tmp_path) -> list[str]:
    """A command of docs/scale.md at a tiny size, in a temporary folder, with this interpreter's venv."""
    args = shlex.split(line)
    venv_bin = Path(sys.executable).parent
    args[0] = sys.executable if args[0] == ".venv/bin/python" else str(venv_bin / Path(args[0]).name)
    script = args[1] if len(args) > 1 else ""
    if script == "recipes/compare.py":
        swap = {"algorithms": "algorithms=[q]", "layouts": "layouts=[simple]", "seeds": "seeds=1",
                "out": f"out={tmp_path / Path(line.split('out=')[1].split()[0]).name}"}
        args = [swap.get(a.partition("=")[0], a) for a in args] + TINY_STUDY
    elif script == "recipes/ppo_dynamic.py":
        args = [f"run_dir={tmp_path / 'ppo_ray'}" if a.startswith("run_dir=") else a for a in args] + TINY_PPO
    elif script == "benchmarks/ray_throughput.py":
        args += ["--layout", "simple", "--num-envs", "2", "--steps", "2", "--batches", "1", "--collectors", "1"]
    elif args[1:3] == ["start", "--head"]:
        with socket.socket() as s:  # a free port on this machine rather than 6379
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        args = [f"--port={port}" if a.startswith("--port=") else a for a in args]
        args += ["--include-dashboard=false"]
    return args


def test_scale_md_commands_run_at_tiny_size(tmp_path, monkeypatch):
    """Every bash line of docs/scale.md not marked '# needs a cluster' runs at a tiny size (pip's line is README's
    test command, which installed the extra: checked, not rerun), all on the one-node cluster of `ray start
    --head` (the commands without an address join a Ray that runs here); the scripts run in this process as
    `python script args` would (runpy), each connecting afresh; the PPO recipe on 2 Ray actors checks the
    curriculum in every actor. The cluster YAML passes Ray's own checks (what `ray up` does
    before it connects); the submitit example submits run_study with a valid study (a stand-in executor)."""
    if importlib.util.find_spec("ray") is None:
        pytest.skip("Ray is not installed (pip install -e .[ray])")
    root = DOCS.parent
    text = (DOCS / "scale.md").read_text()
    lines = [ln.strip() for block in _blocks(text, "bash") for ln in block.splitlines() if ln.strip()]
    cluster = [ln for ln in lines if ln.endswith(CLUSTER_ONLY) or f"{CLUSTER_ONLY}:" in ln]
    assert [ln.split()[1] for ln in cluster] == ["start", "up", "exec", "attach", "down"]
    pin = re.search(r"^ray = \[(.*)\]$", (root / "pyproject.toml").read_text(), re.M).group(1)
    assert pin == f'"ray[default]=={importlib.metadata.version("ray")}"'  # the extra pins what is installed
    local = [ln for ln in lines if ln not in cluster]
    assert local[0] == '.venv/bin/pip install -q -e ".[ray]"'
    # one Ray for all (each command starting its own would cost seconds apiece; a study starting its own Ray is
    # tests/test_ray.py's): `ray start --head` first, the commands join it, `ray stop` last
    order = {"start": 0, "benchmarks/ray_throughput.py": 1, "recipes/compare.py": 2, "recipes/ppo_dynamic.py": 3,
             "stop": 5}
    import ray

    monkeypatch.chdir(root)
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    threads = torch.get_num_threads()
    ran = []
    try:
        for line in sorted(local[1:], key=lambda ln: order[ln.split()[1]] + 2 * ("address=auto" in ln)):
            args = _tiny(line, tmp_path)
            if args[0] == sys.executable:  # a script: in this process (as `python script args`), not connected yet
                ray.shutdown()
                monkeypatch.setattr(sys, "argv", args[1:])
                try:
                    runpy.run_path(args[1], run_name="__main__")
                except SystemExit as e:
                    assert e.code in (0, None), f"{line}: {e}"
            else:
                done = subprocess.run(args, capture_output=True, text=True, timeout=120)
                assert done.returncode == 0, f"{line}\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
            ran.append(line.split()[1] + (" address=auto" if "address=auto" in line else ""))
    finally:
        ray.shutdown()
        torch.set_num_threads(threads)
        if ran and ran[-1] != "stop":
            subprocess.run([str(Path(sys.executable).parent / "ray"), "stop"], capture_output=True, timeout=120)
    assert ran == ["start", "benchmarks/ray_throughput.py", "recipes/compare.py", "recipes/ppo_dynamic.py",
                   "recipes/compare.py address=auto", "stop"], ran
    for study in ("study_ray", "study_cluster"):
        assert (tmp_path / study / "report.md").exists() and (tmp_path / study / "q_simple_s0/summary.json").exists()
    records = list(csv.DictReader(open(tmp_path / "ppo_ray" / "episodes.csv")))  # curriculum 1 -> 0 by frame 64
    fixed = float(records[-1]["start_distance"])
    assert len({float(r["start_distance"]) for r in records if int(r["frames"]) <= 32}) > 3
    assert {float(r["start_distance"]) for r in records if int(r["frames"]) > 96} == {fixed}
    assert json.loads((tmp_path / "ppo_ray" / "config.json").read_text())["collector"] == "ray"

    import yaml
    from ray.autoscaler._private.commands import _bootstrap_config

    [cluster_yaml] = _blocks(text, "yaml")
    config = _bootstrap_config(yaml.safe_load(cluster_yaml), no_config_cache=True)  # what `ray up` checks first
    assert config["provider"]["type"] == "local" and len(config["provider"]["worker_ips"]) == 2

    from guidedog.analysis.study import StudyConfig, plan, run_study

    submitted = []

    class Executor:  # submitit's AutoExecutor as far as the example uses it
        def __init__(self, folder):
            self.folder = folder

        def update_parameters(self, **params):
            self.params = params

        def submit(self, fn, *args):
            submitted.append((fn, args))
            return types.SimpleNamespace(job_id="1", result=lambda: {"runs": {}})

    [example] = _blocks(text, "python")
    sys.modules["submitit"] = types.SimpleNamespace(AutoExecutor=Executor)
    try:
        exec(compile(example, "docs/scale.md", "exec"), {})
    finally:
        del sys.modules["submitit"]
    [(fn, (cfg,))] = submitted
    assert fn is run_study and isinstance(cfg, StudyConfig) and len(plan(cfg)) == 30
