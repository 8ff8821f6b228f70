"""The study on Ray: each run is one Ray task that runs the same per-run process as the local backend.

>>> run_study(StudyConfig(..., backend="ray"))                       # a Ray started here
>>> run_study(StudyConfig(..., backend="ray", address="auto"))       # the cluster this machine is part of

Why a task that starts the run's own process (``processes._launch``, what ``backend=local`` runs) rather than training
inside the Ray worker: the run gets a fresh interpreter (no state left by an earlier task in a reused worker), its
stdout goes to the run's ``train.log`` as before, a crash in C loses only that process, and the run folder and its
records are the same as with local processes. The child dies with its worker (``PR_SET_PDEATHSIG``).

Retries: the driver keeps only the interrupted folders that can go on (``run["resume"]``, as the local backend does)
and deletes the others before it starts, so a task that finds its folder already holding a run goes on with it: a
study run interrupted earlier, or a retry of itself when its worker died (Ray retries it, ``max_retries``) or the
training process was killed by a signal (the task raises :class:`RunInterrupted`, which Ray retries too). It
resumes the run from its last checkpoint (``resume=<run folder>``: exact for single-process collection, see
docs/reliability.md) and appends to ``train.log``; what is lost is the work since that checkpoint, which the task
measures and the study logs. A run that fails with an error (a Python exception, written to error.txt) is not
retried: it would fail again.

Results live where the driver reads them: ``out=`` must be on storage every node sees (docs/scale.md).
"""

from __future__ import annotations

import csv
import fcntl
import os
import re
import shutil
import signal
import socket
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

from guidedog.analysis.processes import _launch, _on_sigterm, _Terminated, prepare, record_failure
from guidedog.config import ConfigError
from guidedog.errors import require_ray

LOCK_WAIT_S = 60.0  # a retried run waits this long for the killed attempt's process to release the folder
RESUMED = re.compile(r"resumed .* at (\d+) frames")
_ADDRESS = re.compile(r"^(?:ray://)?([A-Za-z0-9_.\-]+|\[[0-9A-Fa-f:]+\]):(\d{1,5})$")


class RunInterrupted(Exception):
    """The run's training process was killed by a signal (not an error of the run): Ray retries the task."""


# ---------------------------------------------------------------------------------------------------- address
def check_address(address: str, reach: bool = True) -> str:
    """``''`` (start Ray here), ``auto``, ``ray://HOST:PORT`` or ``HOST:PORT``; anything else is a one-line error.
    With ``reach``, a host and port are tried with a plain TCP connect first, so an unreachable cluster is an error
    in seconds (Ray itself waits for a minute or more)."""
    address = address.strip()
    if address in ("", "auto"):
        return address
    match = _ADDRESS.match(address)
    if not match or not 0 < int(match.group(2)) < 65536:
        raise ConfigError(f"address={address!r}: expected auto, ray://HOST:PORT (Ray Client) or HOST:PORT (the "
                         "head node's GCS, from a machine of the cluster)")
    if not reach:
        return address
    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    try:
        with socket.create_connection((parts.hostname, parts.port), timeout=5):
            pass
    except OSError as e:
        raise ConfigError(f"address={address}: cannot reach the Ray cluster ({e.strerror or e}); is `ray start "
                         "--head` running there and the port open?") from None
    return address


def preflight(cfg) -> str:
    """Before anything is written: Ray is installed (else a one-line error naming the extra) and the address is
    well formed and reachable. Returns the address to connect to (``RAY_ADDRESS`` when ``address`` is empty)."""
    ray = require_ray("backend=ray")
    if cfg.workers < 1:
        raise ConfigError("workers must be at least 1")
    if ray.is_initialized():  # used as it is (a library caller's own Ray); the address must still be well formed
        return check_address(cfg.address, reach=False)
    return check_address(cfg.address or os.environ.get("RAY_ADDRESS", ""))


def connect(cfg):
    """Ray, connected: an already initialised Ray in this process is used as it is; ``address=''`` starts one
    here with ``workers * cpus_per_run`` CPUs (or joins ``RAY_ADDRESS``, or a ``ray start`` on this machine);
    else the cluster at ``address``. Returns ``(ray, started)``: ``started`` when this call initialised it (shut
    down at the end)."""
    from guidedog.collectors.ray_runtime import init_ray  # here: a task's worker imports this module, not torch

    address = preflight(cfg)
    try:
        started = init_ray("backend=ray", num_cpus=cfg.workers * cfg.cpus_per_run, address=address)
    except ConnectionError as e:
        raise ConfigError(f"address={address}: {' '.join(str(e).split())}") from None
    return require_ray("backend=ray"), started


# ---------------------------------------------------------------------------------------------------- the task
def _last_frames(path: Path) -> int:
    """The frame count of the last episode ``episodes.csv`` recorded (0 if none)."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            frames = [row["frames"] for row in csv.DictReader(f) if row.get("frames", "").isdigit()]
    except OSError:
        return 0
    return int(frames[-1]) if frames else 0


def _wait_unlocked(folder: Path, timeout: float = LOCK_WAIT_S) -> None:
    """Until no process holds the run folder's lock (the killed attempt's process may still be exiting)."""
    lock = folder / "run.lock"
    deadline = time.monotonic() + timeout
    while lock.exists():
        with open(lock, "a") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{folder} is still locked after {timeout:.0f} s") from None
                time.sleep(0.2)
                continue
            fcntl.flock(f, fcntl.LOCK_UN)
            return


def run_task(run: dict) -> dict:
    """One run on a Ray worker (``run``: a planned run with ``dir`` as a string). A fresh folder starts the run;
    one that already holds its config is a retry of this task and resumes from its checkpoint. Returns
    ``{"returncode", "node", "resumed": [{"checkpoint_frames", "recorded_frames", "lost_frames"}, ...]}``."""
    folder = Path(run["dir"])
    note = folder / "retries.txt"
    if (folder / "summary.json").exists():  # an earlier attempt finished, then its worker died
        return {"returncode": 0, "node": socket.gethostname(), "resumed": _read_notes(note)}
    args, mode, recorded = list(run["args"]), "w", None
    if (folder / "config.json").exists():
        _wait_unlocked(folder)
        recorded = _last_frames(folder / "episodes.csv")
        args, mode = [*args, f"resume={folder}"], "a"
        with open(folder / "train.log", "a") as log:
            log.write(f"\n--- retry on {socket.gethostname()}: resuming from the last checkpoint ---\n")
    elif folder.exists():  # died before the run folder was set up: nothing to resume
        shutil.rmtree(folder)
    start = (folder / "train.log").stat().st_size if mode == "a" else 0
    proc = _launch({**run, "dir": folder}, args=args, log_mode=mode)
    code = proc.wait()
    if recorded is not None:
        text = (folder / "train.log").read_text(errors="replace")[start:]
        match = RESUMED.search(text)
        checkpoint = int(match.group(1)) if match else 0
        with open(note, "a") as f:
            f.write(f"{checkpoint} {recorded} {max(recorded - checkpoint, 0)}\n")
    if code < 0 and not (folder / "summary.json").exists():
        raise RunInterrupted(f"{run['name']}: the training process was killed by signal {-code}")
    return {"returncode": code, "node": socket.gethostname(), "resumed": _read_notes(note)}


def _read_notes(path: Path) -> list[dict]:
    """retries.txt: one line per resumed attempt, ``checkpoint_frames recorded_frames lost_frames``."""
    try:
        lines = path.read_text().split("\n")
    except OSError:
        return []
    keys = ("checkpoint_frames", "recorded_frames", "lost_frames")
    return [dict(zip(keys, map(int, line.split()))) for line in lines if len(line.split()) == 3]


# ---------------------------------------------------------------------------------------------------- driver
def execute_ray(runs: list[dict], cfg, log=print) -> dict[str, list]:
    """Train the runs not yet finished as Ray tasks (``cpus_per_run`` CPUs each, ``max_retries`` retries);
    the outcome as :func:`guidedog.analysis.study.execute` returns it, plus ``"resumed"``: one entry per retry
    that resumed a run (its name, the checkpoint's frames, the frames recorded before the failure, their
    difference: the frames lost)."""
    preflight(cfg)
    todo, outcome = prepare(runs, log)
    outcome["resumed"] = []
    if not todo:
        return outcome
    ray, started = connect(cfg)
    task = ray.remote(run_task).options(num_cpus=cfg.cpus_per_run, max_retries=cfg.max_retries,
                                        retry_exceptions=[RunInterrupted], name="guidedog-run")
    pending, t0 = {}, {}
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        for i, run in enumerate(todo, 1):
            ref = task.remote({**run, "dir": str(run["dir"])})
            pending[ref], t0[run["name"]] = run, time.time()
            log(f"[{i}/{len(todo)}] submitted {run['name']}")
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                run = pending.pop(ref)
                _collect(ray, ref, run, time.time() - t0[run["name"]], outcome, log)
    except (_Terminated, KeyboardInterrupt):
        log("interrupted: cancelling the runs in progress (they resume from their last checkpoint next time)")
        for ref in pending:
            ray.cancel(ref, force=True)
        raise SystemExit(143) from None
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if started:
            ray.shutdown()
    return outcome


def _collect(ray, ref, run: dict, seconds: float, outcome: dict, log) -> None:
    name = run["name"]
    try:
        result = ray.get(ref)
    except Exception as e:  # the worker died more than max_retries times, or the task itself failed
        first = next((ln for ln in str(e).splitlines() if ln.strip()), type(e).__name__)
        record_failure(run, f"the Ray task failed after its retries: {type(e).__name__}: {first}", outcome, log)
        return
    for resumed in result["resumed"]:
        outcome["resumed"].append({"name": name, **resumed})
        log(f"retried {name}: resumed from its checkpoint at {resumed['checkpoint_frames']} frames "
            f"({resumed['lost_frames']} recorded frames lost)")
    summary = Path(run["dir"]) / "summary.json"
    if result["returncode"] == 0 and summary.exists():
        outcome["ran"].append(name)
        log(f"done {name} in {seconds:.0f} s")
    elif result["returncode"] == 0:
        record_failure(run, f"the run finished on node {result['node']} but {summary} is not visible here: out= "
                            "must be on storage that every node of the cluster shares", outcome, log)
    else:
        record_failure(run, f"the training process exited with code {result['returncode']} without a summary "
                            "(see train.log)", outcome, log)


__all__ = ["RunInterrupted", "check_address", "connect", "execute_ray", "preflight", "run_task"]
