"""The uniform average of a run's late snapshot weights, as a run folder ``guidedog eval`` scores like any other:
does weight averaging (Nikishin et al. 2018, "Improving stability in deep reinforcement learning with weight
averaging") steady a final policy that swings from one evaluation to the next?

    python recipes/ppo_handler.py ... snapshots=true run_dir=RUN   # frames_<N>.pt at every periodic evaluation
    python benchmarks/average_snapshots.py RUN --from-frames 344064 [--out RUN_avg]
    guidedog eval RUN_avg episodes=100                             # against: guidedog eval RUN episodes=100

Every floating-point tensor of every module is the mean over the snapshots taken at ``--from-frames`` or later
(``RUN/checkpoints/frames_<N>.pt``); the rest (counters, meta) is the last snapshot's. ``--out`` (default
``RUN_avg``) gets RUN's ``config.json`` and the average as ``checkpoints/last.pt``; it must not exist yet, so no
evaluation already written there is replaced. An offline measure, made after a run ended from the weights it
saved; the training option ``average_from`` (:class:`guidedog.training.hooks.WeightAverageHook`) averages every
update instead, during the run.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import torch

from guidedog.errors import one_line_errors
from guidedog.training.checkpoint import load_checkpoint, save_checkpoint, snapshots


def late_snapshots(run: Path, start: int) -> list[Path]:
    """RUN's snapshot files of ``start`` frames or more, oldest first; an error names what is missing."""
    if not (run / "config.json").is_file():
        raise ValueError(f"{str(run)!r} is not a run folder (no config.json)")
    found = snapshots(run)
    if not found:
        raise ValueError(f"{str(run)!r} has no snapshots (checkpoints/frames_<N>.pt): train it with "
                         "snapshots=true")
    late = [p for n, p in found if n >= start]
    if not late:
        raise ValueError(f"--from-frames {start}: the last snapshot of {str(run)!r} is at {found[-1][0]} frames")
    return late


def average(paths: list[Path]) -> dict:
    """The last checkpoint's state with every floating-point module tensor replaced by the mean over ``paths``."""
    states = [load_checkpoint(p) for p in paths]
    state = states[-1]
    for name, tensors in state["modules"].items():
        for key, value in tensors.items():
            if torch.is_tensor(value) and value.is_floating_point():
                tensors[key] = torch.stack([s["modules"][name][key] for s in states]).mean(dim=0)
    return state


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path)
    parser.add_argument("--from-frames", type=int, required=True, help="average the snapshots from this frame on")
    parser.add_argument("--out", type=Path, help="the averaged run folder (default RUN_avg; must not exist)")
    args = parser.parse_args(argv)
    out = args.out or args.run.with_name(args.run.name + "_avg")
    with one_line_errors():
        if out.exists():
            raise ValueError(f"{str(out)!r} exists: give another --out (nothing there is replaced)")
        paths = late_snapshots(args.run, args.from_frames)
        state = average(paths)
        state.pop("format", None)  # save_checkpoint writes its own
        (out / "checkpoints").mkdir(parents=True)
        shutil.copy(args.run / "config.json", out / "config.json")
        save_checkpoint(out / "checkpoints" / "last.pt", state)
        print(f"{out}: the mean of {len(paths)} snapshots ({', '.join(p.stem for p in paths)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
