"""Soak: a long PPO run with the resident memory and open files sampled as it goes (flat = no leak).

    python benchmarks/soak.py [--frames 1000000] [--layout dynamic] [--every 50000] [--out runs/soak]

Trains ``ppo`` on its defaults for ``--frames`` frames (evaluations and checkpoints as usual, every
``--every`` frames), samples RSS (``/proc/self/statm``) and the open files (apart from the CSV logger's one per
metric name, counted on their own) after every ``--every`` frames into ``<out>/soak.csv`` (written as it goes),
and prints the growth of each after the first 100k frames. Passes when RSS grows by less than 5% and the open
files do not grow. Rerun with the same ``--out`` to
resume an interrupted soak (the samples continue).
"""

from __future__ import annotations

import argparse
import csv
import os
from pathlib import Path

from guidedog.training import Hook, train


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def open_files(metrics: Path) -> tuple[int, int]:
    """(open files other than the CSV logger's, the logger's): the CSV logger keeps one file open per metric
    name, and a metric first logged late (e.g. median steps to the goal, once one is reached) adds one."""
    targets = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            targets.append(os.readlink(f"/proc/self/fd/{fd}"))
        except OSError:  # the descriptor listdir itself used, closed by now
            pass
    logger = sum(t.startswith(str(metrics.resolve())) for t in targets)
    return len(targets) - logger, logger


class Sampler(Hook):
    name = "soak_sampler"

    def __init__(self, path: Path, every: int):
        self.path, self.every, self.next = path, every, every

    def on_update(self, trainer):
        if trainer.frames >= self.next:
            new = not self.path.exists()
            with self.path.open("a", newline="") as f:
                writer = csv.writer(f)
                if new:
                    writer.writerow(["frames", "rss_mb", "open_files", "logger_files"])
                writer.writerow([trainer.frames, f"{rss_mb():.1f}", *open_files(self.path.parent / "metrics")])
            self.next += self.every

    def state_dict(self):
        return {"next": self.next}

    def load_state_dict(self, state):
        self.next = state["next"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--layout", default="dynamic")
    parser.add_argument("--every", type=int, default=50_000)
    parser.add_argument("--out", default="runs/soak")
    args = parser.parse_args()
    out = Path(args.out)
    samples = out / "soak.csv"
    sampler = Sampler(samples, args.every)
    if (out / "config.json").exists():
        train("ppo", resume=str(out), total_frames=args.frames, progress=False, hooks=[sampler])
    else:
        train("ppo", layout=args.layout, total_frames=args.frames, eval_every=args.every, media=False,
              progress=False, run_dir=str(out), hooks=[sampler])
    rows = list(csv.DictReader(samples.open()))
    base = next((r for r in rows if int(r["frames"]) >= 100_000), rows[0])
    last = rows[-1]
    rss_growth = float(last["rss_mb"]) / float(base["rss_mb"]) - 1
    files_growth = int(last["open_files"]) - int(base["open_files"])
    print(f"RSS {base['rss_mb']} MiB at {base['frames']} frames, {last['rss_mb']} MiB at {last['frames']}: "
          f"{rss_growth:+.1%} (target < +5%); open files {base['open_files']} -> {last['open_files']} "
          f"({files_growth:+d}, target 0), the logger's {base.get('logger_files')} -> {last.get('logger_files')}")
    if rss_growth >= 0.05 or files_growth > 0:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
