"""kill -9 at any moment: a run is SIGKILLed at random moments, resumed each time, and must end as the unbroken run.

    python benchmarks/crash.py [--algorithms q,dqn,ppo] [--kills 20] [--frames 2048] [--seed 0]

For each algorithm: train an unbroken reference run; then start the same run in a fresh process, kill it with
SIGKILL after a random delay (uniform over the reference's wall time: collection, updates, evaluations, checkpoint
writes and record flushes all get hit), check that every file is readable (config.json, episodes.csv,
evaluations.csv, checkpoints/last.pt), resume it (``resume=FOLDER``) and kill it again, ``--kills`` times; then
let it finish. It passes when every resume worked, episodes.csv reads as one unbroken run (episodes 1..n, frames
non-decreasing) and the final records and weights equal the unbroken run's bit for bit. Prints the kills
survived per algorithm.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from guidedog.logging import read_records
from guidedog.training.checkpoint import CheckpointError, load_checkpoint

TINY = ["layout=dynamic", "num_envs=4", "time_limit=40", "train_time_limit=16", "eval_episodes=2", "eval_every=256",
        "progress=false", "media=false"]
PER_ALGO = {"q": [], "dqn": ["frames_per_batch=32", "learning_starts=128", "batch_size=32", "replay_size=2000"],
            "ppo": ["frames_per_batch=128", "minibatch_size=64", "epochs=2"], "hybrid_q": []}


def command(algo: str, frames: int, run_dir: Path, resume: bool) -> list[str]:
    where = ([f"resume={run_dir}"] if resume
             else [*TINY, *PER_ALGO[algo], f"total_frames={frames}", f"run_dir={run_dir}"])
    return [sys.executable, "-m", "guidedog.cli", "train", algo, *where]


def run(cmd: list[str], kill_after: float | None = None) -> tuple[int, str]:
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if kill_after is not None:
        try:
            out, _ = proc.communicate(timeout=kill_after)
            return proc.returncode, out
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
    out, _ = proc.communicate()
    return proc.returncode, out


def readable(run_dir: Path) -> list[str]:
    """Problems with the folder's files after a kill (empty: all readable)."""
    problems = []
    if not (run_dir / "config.json").exists():  # killed before the run began: nothing may have been written
        return [f"{p.name} written before config.json" for p in run_dir.glob("*.csv")] if run_dir.exists() else []
    try:
        json.loads((run_dir / "config.json").read_text())
    except (OSError, ValueError) as e:
        problems.append(f"config.json: {e}")
    for name in ("episodes.csv", "evaluations.csv"):
        path = run_dir / name
        if path.exists():
            try:
                path.read_text().splitlines()
            except (OSError, UnicodeDecodeError) as e:
                problems.append(f"{name}: {e}")
    if (run_dir / "checkpoints" / "last.pt").exists():
        try:
            load_checkpoint(run_dir)
        except CheckpointError as e:
            problems.append(str(e))
    return problems


def unbroken(records: list[dict]) -> bool:
    episodes = [r["episode"] for r in records]
    frames = [r["frames"] for r in records]
    return episodes == list(range(1, len(records) + 1)) and frames == sorted(frames)


def same_weights(a: Path, b: Path) -> bool:
    wa, wb = load_checkpoint(a)["modules"], load_checkpoint(b)["modules"]
    return all(torch.equal(v, wb[m][k]) for m in wa for k, v in wa[m].items() if torch.is_tensor(v))


def crash_test(algo: str, kills: int, frames: int, rng: np.random.Generator, root: Path) -> dict:
    ref = root / f"{algo}_reference"
    t0 = time.time()
    code, out = run(command(algo, frames, ref, resume=False))
    wall = time.time() - t0
    if code != 0:
        raise SystemExit(f"the reference run failed:\n{out}")
    folder = root / f"{algo}_killed"
    survived, problems, started = 0, [], False
    for _ in range(kills):
        delay = float(rng.uniform(1.0, wall))
        code, out = run(command(algo, frames, folder, resume=started), kill_after=delay)
        if code not in (0, -signal.SIGKILL):
            problems.append(f"exit {code}: {out.strip().splitlines()[-1] if out.strip() else ''}")
            break
        started = started or (folder / "config.json").exists()
        found = readable(folder)
        if found:
            problems.extend(found)
            break
        survived += 1
    code, out = run(command(algo, frames, folder, resume=started))
    if code != 0:
        problems.append(f"final resume failed: {out.strip().splitlines()[-1] if out.strip() else code}")
        return {"algorithm": algo, "kills_survived": survived, "kills": kills, "problems": problems}
    records, reference = read_records(folder / "episodes.csv"), read_records(ref / "episodes.csv")
    aside = folder / "episodes.after_checkpoint.csv"
    return {
        "algorithm": algo, "kills": kills, "kills_survived": survived, "reference_seconds": round(wall, 1),
        "unbroken": unbroken(records) and len(records) == len(reference),
        "records_equal": (folder / "episodes.csv").read_text() == (ref / "episodes.csv").read_text(),
        "evaluations_equal": _evals(folder) == _evals(ref), "weights_equal": same_weights(folder, ref),
        "rows_moved_aside": len(read_records(aside)) if aside.exists() else 0, "problems": problems,
    }


def _evals(folder: Path) -> list[list[str]]:
    lines = [line.split(",") for line in (folder / "evaluations.csv").read_text().splitlines()]
    drop = lines[0].index("wall_seconds")
    return [line[:drop] + line[drop + 1:] for line in lines]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algorithms", default="q,dqn,ppo")
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--frames", type=int, default=2048)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", default="", help="keep the run folders here")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    root = Path(args.keep or tempfile.mkdtemp(prefix="guidedog_crash_"))
    root.mkdir(parents=True, exist_ok=True)
    os.environ.pop("GUIDEDOG_DEBUG", None)
    results = [crash_test(a, args.kills, args.frames, rng, root) for a in args.algorithms.split(",")]
    for r in results:
        ok = not r["problems"] and r.get("unbroken") and r.get("records_equal") and r.get("weights_equal")
        print(f"{r['algorithm']:>9}: {r['kills_survived']}/{r['kills']} kills survived, "
              f"records {'equal' if r.get('records_equal') else 'DIFFER'}, evaluations "
              f"{'equal' if r.get('evaluations_equal') else 'DIFFER'}, weights "
              f"{'equal' if r.get('weights_equal') else 'DIFFER'}, episodes.csv "
              f"{'unbroken' if r.get('unbroken') else 'BROKEN'}, {r.get('rows_moved_aside', 0)} rows moved aside "
              f"(reference {r.get('reference_seconds', '?')} s) {'PASS' if ok else 'FAIL ' + str(r['problems'])}")
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)
    if not all(not r["problems"] and r.get("records_equal") and r.get("weights_equal") for r in results):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
