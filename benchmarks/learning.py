"""Learning quality of the recipe defaults: algorithms x layouts x seeds, then a 100-episode greedy evaluation.

    python benchmarks/learning.py [algorithms=[q,dqn,ppo]] [layouts=[simple,dynamic]] [seeds=3] [workers=1]
                                  [eval_episodes=100] [out=runs/learning]

Drives the comparison study's runner (resumable: finished runs are kept and skipped, interrupted ones restart;
run it again in a later sitting to fill the table in), trains each run on its algorithm's defaults (the recipes'
defaults), evaluates the best checkpoint (by greedy success during training) over ``eval_episodes`` episodes
from the fixed start, and prints per run and per algorithm x layout: success rate, median steps to the goal,
SPL, collisions and falls per episode, frames and wall time to first reach 90% greedy success (from the
periodic evaluations), and the run's frames and wall time. The table is also written to ``<out>/learning.md``.
"""

from __future__ import annotations

import csv
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from guidedog.analysis.study import StudyConfig, run_study
from guidedog.config import option, parse_cli


@dataclass
class LearningConfig:
    algorithms: list[str] = option(["q", "dqn", "ppo"], "registered algorithm names")
    layouts: list[str] = option(["simple", "dynamic"], "layouts")
    seeds: int = option(3, "seeds per algorithm x layout")
    total_frames: int = option(0, "frames per run; 0: each algorithm's own default (what its recipe trains)")
    workers: int = option(1, "runs at a time (each already uses both cores for physics)")
    eval_episodes: int = option(100, "greedy episodes of the final evaluation")
    out: str = option("runs/learning", "study folder")
    overrides: list[str] = option([], "key=value for every run (algo.key=value for one algorithm)")


def final_evaluation(run_dir: Path, episodes: int) -> dict:
    """Greedy success etc. of the run's best checkpoint over ``episodes`` fixed-start episodes (cached): the same
    evaluation as ``guidedog eval RUN checkpoint=best`` (seed + 20000, streams training never used)."""
    cache = run_dir / f"final_eval_{episodes}.json"
    if cache.exists():
        return json.loads(cache.read_text())
    import torch

    from guidedog.training.evaluation import evaluate_run

    torch.set_num_threads(1)
    result = evaluate_run(run_dir, checkpoint="best", episodes=episodes)
    cache.write_text(json.dumps(result, indent=2))
    return result


def time_to(run_dir: Path, threshold: float = 0.9) -> tuple[float, float]:
    """Frames and wall seconds at the first periodic evaluation reaching ``threshold`` success (nan if never)."""
    path = run_dir / "evaluations.csv"
    if path.exists():
        with path.open(newline="") as f:
            for row in csv.DictReader(f):
                if float(row["success_rate"]) >= threshold:
                    return float(row["frames"]), float(row.get("wall_seconds") or "nan")
    return float("nan"), float("nan")


def fmt(x: float, spec: str = ".0f") -> str:
    return "-" if x is None or not np.isfinite(x) else format(x, spec)


def main(argv: list[str]) -> None:
    cfg = parse_cli(LearningConfig(), argv)
    study = StudyConfig(algorithms=cfg.algorithms, layouts=cfg.layouts, seeds=cfg.seeds, total_frames=cfg.total_frames,
                        workers=cfg.workers, out=cfg.out, overrides=cfg.overrides)
    run_study(study, argv=["benchmarks/learning.py", *argv])
    header = ("| algorithm | layout | seed | success | median steps | SPL | collisions/ep | falls/ep | "
              "frames to 90% | wall to 90% (s) | frames | wall (s) |")
    lines = [header, "|" + "---|" * 12]
    groups: dict[tuple[str, str], list[dict]] = {}
    for algorithm in cfg.algorithms:
        for layout in cfg.layouts:
            for seed in range(cfg.seeds):
                run_dir = Path(cfg.out) / f"{algorithm}_{Path(layout).stem}_s{seed}"
                if not (run_dir / "summary.json").exists():
                    lines.append(f"| {algorithm} | {layout} | {seed} | (not finished) |" + " |" * 8)
                    continue
                summary = json.loads((run_dir / "summary.json").read_text())
                ev = final_evaluation(run_dir, cfg.eval_episodes)
                f90, w90 = time_to(run_dir)
                row = {**ev, "f90": f90, "w90": w90, "frames": summary["frames"], "wall": summary["wall_seconds"]}
                groups.setdefault((algorithm, layout), []).append(row)
                lines.append(
                    f"| {algorithm} | {layout} | {seed} | {ev['success_rate']:.0%} | "
                    f"{fmt(ev['median_steps_to_goal'])} | {ev['spl']:.2f} | {ev['collisions']:.2f} | "
                    f"{ev['fell']:.2f} | {fmt(f90)} | {fmt(w90)} | {row['frames']} | {row['wall']:.0f} |")
    lines += ["", "| algorithm | layout | seeds | success (mean, min-max) | SPL | collisions/ep | frames to 90% |",
              "|---|---|---|---|---|---|---|"]
    for (algorithm, layout), rows in groups.items():
        s = np.array([r["success_rate"] for r in rows])
        f90 = np.array([r["f90"] for r in rows])
        lines.append(f"| {algorithm} | {layout} | {len(rows)} | {s.mean():.0%} ({s.min():.0%}-{s.max():.0%}) | "
                     f"{np.mean([r['spl'] for r in rows]):.2f} | {np.mean([r['collisions'] for r in rows]):.2f} | "
                     f"{fmt(np.nanmean(f90)) if np.isfinite(f90).any() else '-'} "
                     f"({int(np.isfinite(f90).sum())}/{len(rows)} reached) |")
    table = "\n".join(lines)
    print(table)
    (Path(cfg.out) / "learning.md").write_text(
        f"Command: `python benchmarks/learning.py {' '.join(argv)}`\n\n"
        f"Greedy evaluation of each run's best checkpoint over {cfg.eval_episodes} episodes from the fixed "
        f"start.\n\n{table}\n")


if __name__ == "__main__":
    main(sys.argv[1:])
