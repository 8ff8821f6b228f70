"""The runs of a study as processes on this machine: one fresh interpreter per run (``backend=local``), and the
pieces the Ray backend shares (the per-run child, its launch, which runs are left to do, a failure's record).

Why processes rather than threads or a pool: the loops are CPU-bound Python, and one run that crashes (even in C)
must not take the others down.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path


def train_recipe(recipe: str, run_dir: Path, seed: int, overrides: list[str]) -> None:
    """Train ``recipe`` into ``run_dir`` in a fresh interpreter, resumably, as the benchmarks do: a run that
    finished (``summary.json``) is kept, one with a checkpoint resumed, one without started again."""
    run_dir = Path(run_dir)
    if (run_dir / "summary.json").is_file():
        return
    if (run_dir / "checkpoints" / "last.pt").is_file():
        args = [f"resume={run_dir}"]
    else:
        shutil.rmtree(run_dir, ignore_errors=True)
        args = [f"seed={seed}", f"run_dir={run_dir}", "media=false", *overrides]
    print(f"training {run_dir} ({' '.join(args)})", flush=True)
    subprocess.run([sys.executable, recipe, *args], check=True)


def _child(algorithm: str, args: list[str], run_dir: str) -> None:
    """One run in a fresh process (stdout/stderr already go to train.log): one torch thread, the traceback to
    error.txt on failure."""
    folder = Path(run_dir)
    _die_with_parent()
    try:
        import torch  # here, not at the top: a Ray worker that only launches this process never loads torch

        from guidedog.algorithms import get_algorithm
        from guidedog.config import apply_overrides
        from guidedog.training import train

        torch.set_num_threads(1)
        cfg = apply_overrides(get_algorithm(algorithm).default_config(), args)
        train(algorithm, cfg)
    except BaseException:
        (folder / "error.txt").write_text(traceback.format_exc())
        traceback.print_exc()
        raise SystemExit(1) from None


_CHILD = "import json, sys; from guidedog.analysis.processes import _child; _child(*json.loads(sys.argv[1]))"


def _launch(run: dict, args: list[str] | None = None, log_mode: str = "w") -> subprocess.Popen:
    """A fresh interpreter per run (``python -c``), not ``multiprocessing``: nothing of the caller's main module
    is re-imported (unguarded scripts and notebooks work) and a crash in C only loses that run. ``args``: the
    run's overrides (default ``run["args"]``; the Ray backend adds ``resume=``); ``log_mode="a"`` appends to
    train.log. The child dies with the process that launched it (this one: the study, or a Ray worker)."""
    run_dir = Path(run["dir"])
    run_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    package_root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH", "")) if p)
    payload = json.dumps([run["algorithm"], list(run["args"] if args is None else args), str(run_dir)])
    with open(run_dir / "train.log", log_mode) as log:
        return subprocess.Popen([sys.executable, "-c", _CHILD, payload], stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env={**env, "GUIDEDOG_STUDY_PID": str(os.getpid())})


def _die_with_parent() -> None:
    """Linux: this run gets SIGTERM if the study process dies (even by SIGKILL), so no orphan keeps writing into
    a folder that the next study run deletes; exits at once if the study is already gone."""
    parent = os.environ.get("GUIDEDOG_STUDY_PID")
    if not sys.platform.startswith("linux") or not parent:
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != int(parent):
        raise SystemExit("the study process is gone")


class _Terminated(Exception):
    """SIGTERM to the study process, raised so that its children are stopped on the way out."""


def _on_sigterm(signum, frame):  # noqa: ARG001 - signal handler signature
    raise _Terminated()


def prepare(runs: list[dict], log=print) -> tuple[list[dict], dict[str, list]]:
    """The runs still to train and the outcome so far (both backends): a finished run (summary.json) is skipped;
    an interrupted one that the study marked ``run["resume"]`` (its saved config is the one planned and it left no
    error.txt) is kept, to go on from its last checkpoint (``continued``); any other unfinished folder (a failed
    run, or one trained with another config) is deleted, to start again from nothing (``restarted``)."""
    outcome: dict[str, list] = {"skipped": [], "continued": [], "restarted": [], "ran": [], "failed": []}
    todo = []
    for run in runs:
        if (run["dir"] / "summary.json").exists():
            outcome["skipped"].append(run["name"])
            continue
        if run.get("resume"):
            outcome["continued"].append(run["name"])
        elif run["dir"].exists():  # failed, or saved with another config: start again from nothing
            shutil.rmtree(run["dir"])
            outcome["restarted"].append(run["name"])
        todo.append(run)
    if outcome["skipped"]:
        log(f"{len(outcome['skipped'])} finished run(s) skipped")
    if outcome["continued"]:
        log(f"{len(outcome['continued'])} interrupted run(s) go on from their last checkpoint: "
            f"{', '.join(outcome['continued'])}")
    return todo, outcome


def resume_args(run: dict) -> list[str]:
    """A kept run's launch arguments: its own overrides plus ``resume=`` (every override equals the saved config's,
    so the run's ``resolve_config`` accepts them), with a line in its train.log saying where it went on."""
    with open(Path(run["dir"]) / "train.log", "a") as log:
        log.write("\n--- the study was run again: resuming from the last checkpoint ---\n")
    return [*run["args"], f"resume={run['dir']}"]


def record_failure(run: dict, message: str, outcome: dict, log=print) -> None:
    """A run that ended without a summary: error.txt (unless its process wrote one), logged, counted."""
    error = Path(run["dir"]) / "error.txt"
    if not error.exists():
        error.parent.mkdir(parents=True, exist_ok=True)
        error.write_text(message.rstrip("\n") + "\n")
    outcome["failed"].append(run["name"])
    last = [ln for ln in error.read_text(errors="replace").splitlines() if ln.strip()][-1:]
    log(f"FAILED {run['name']}: {last[0] if last else message} (traceback in {error})")


def execute(runs: list[dict], workers: int, log=print) -> dict[str, list[str]]:
    """Train the runs not yet finished, ``workers`` processes at a time; returns run names by outcome."""
    todo, outcome = prepare(runs, log)
    active: dict[str, tuple] = {}
    total, started = len(todo), 0
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        while todo or active:
            while todo and len(active) < workers:
                run = todo.pop(0)
                started += 1
                log(f"[{started}/{total}] start {run['name']}")
                proc = _launch(run, resume_args(run), "a") if run.get("resume") else _launch(run)
                active[run["name"]] = (run, proc, time.time())
            time.sleep(0.2)
            for name, (run, proc, t0) in list(active.items()):
                if proc.poll() is None:
                    continue
                del active[name]
                ok = proc.returncode == 0 and (run["dir"] / "summary.json").exists()
                if ok:
                    outcome["ran"].append(name)
                    log(f"done {name} in {time.time() - t0:.0f} s")
                    continue
                record_failure(run, f"the training process exited with code {proc.returncode} without a summary "
                                    "(killed or crashed; see train.log)", outcome, log)
    except _Terminated:
        log("terminated: stopping the runs in progress (they go on from their last checkpoint on the next study run)")
        raise SystemExit(143) from None
    finally:
        for _run, proc, _t0 in active.values():  # interrupted: stop our children; they resume next time
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return outcome


__all__ = ["execute", "prepare", "record_failure", "resume_args"]
