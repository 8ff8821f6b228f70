"""The results table, honestly: algorithms x mazes x seeds, each run's final policy, beside its best checkpoint.

    python benchmarks/learning.py [algorithms=[ppo,dqn,q,hybrid_q]] [layouts=[simple,dynamic]] [seeds=5]
                                  [workers=1] [episodes=100] [last_evals=5] [out=runs/learning] [train=true]

Drives the comparison study's runner (resumable: finished runs are kept and skipped, interrupted ones go on from
their last checkpoint; run it again in a later sitting to fill the table in), trains each run on its algorithm's
defaults (the recipes' defaults) and evaluates it as a user who trains once would: the **final policy**
(``last.pt``) over ``episodes`` greedy episodes from the fixed start, the same evaluation as ``guidedog eval RUN
checkpoint=last`` (and its JSON in ``RUN/eval/``). Beside it: the mean of the run's last ``last_evals`` periodic
evaluations (did it stay solved?) and its best checkpoint (``best.pt``, picked by the periodic evaluations:
reported, never instead).

Per algorithm x maze: mean over seeds with a percentile-bootstrap 95% CI of success, collision-free success
(reached the goal with no collision), the last evaluations' mean, the best checkpoint's success, collisions per
episode and SPL, and the issue's target checked on every seed. ``train=false`` only evaluates and tabulates what
is there. Writes ``<out>/learning.md`` and ``<out>/learning.json``.
"""

from __future__ import annotations

import csv
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from guidedog.analysis.statistics import bootstrap_mean_ci
from guidedog.analysis.study import StudyConfig, layout_name, run_name, run_study
from guidedog.config import option, parse_cli

# (algorithm, maze) -> (success, collision-free success) every seed's final policy must reach (issue 19); None:
# reported. Hybrid Q's target is tabular Q's figure on the same seed.
TARGETS = {
    ("ppo", "simple"): (0.95, 0.90), ("ppo", "dynamic"): (0.90, 0.80),
    ("dqn", "simple"): (0.95, 0.90), ("dqn", "dynamic"): (0.85, 0.70),
    ("q", "simple"): (0.90, 0.85), ("q", "dynamic"): (0.80, None),
}
RELATIVE_TARGETS = {"hybrid_q": "q"}  # at least this algorithm's final success on every seed


@dataclass
class LearningConfig:
    algorithms: list[str] = option(["ppo", "dqn", "q", "hybrid_q"], "registered algorithm names")
    layouts: list[str] = option(["simple", "dynamic"], "layouts")
    seeds: int = option(5, "seeds per algorithm x layout", minimum=1)
    total_frames: int = option(0, "frames per run; 0: each algorithm's own default (what its recipe trains)")
    workers: int = option(1, "runs at a time (each already uses both cores for physics)", minimum=1)
    episodes: int = option(100, "greedy episodes of each final (and best) evaluation", minimum=1)
    last_evals: int = option(5, "periodic evaluations at the end of training averaged as 'stayed solved'",
                             minimum=1)
    train: bool = option(True, "train the runs still missing (false: evaluate and tabulate what is there)")
    out: str = option("runs/learning", "study folder")
    overrides: list[str] = option([], "key=value for every run (algo.key=value for one algorithm)")


def evaluation(run_dir: Path, checkpoint: str, episodes: int) -> dict:
    """``guidedog eval RUN checkpoint=CHECKPOINT episodes=EPISODES`` (seed + 20000, streams training never used),
    reusing its JSON when it evaluated this checkpoint's frames over as many episodes."""
    from guidedog.envs import resolve_layout
    from guidedog.training.evaluation import default_seed, evaluate_run, evaluated_config, evaluation_json

    frames = json.loads((run_dir / "summary.json").read_text())["frames"]
    _, cfg = evaluated_config(run_dir)  # the walker (eval_body) and the world the evaluation would use
    path = evaluation_json(run_dir, cfg, resolve_layout(cfg.layout).name, checkpoint, default_seed(cfg))
    if path.is_file():
        done = json.loads(path.read_text())
        if done.get("episodes") == episodes and (checkpoint != "last" or done.get("frames") == frames):
            return {k: float("nan") if v is None else v for k, v in done.items()}  # JSON writes NaN as null
    import torch

    torch.set_num_threads(1)
    return evaluate_run(run_dir, checkpoint=checkpoint, episodes=episodes)


def periodic(run_dir: Path) -> list[dict]:
    """The run's periodic greedy evaluations (``evaluations.csv``), as numbers."""
    path = run_dir / "evaluations.csv"
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return [{k: float(v) if v not in ("", None) else float("nan") for k, v in row.items()}
                for row in csv.DictReader(f)]


def run_row(run_dir: Path, episodes: int, last_evals: int) -> dict:
    summary = json.loads((run_dir / "summary.json").read_text())
    final, best = evaluation(run_dir, "last", episodes), evaluation(run_dir, "best", episodes)
    evals = periodic(run_dir)
    tail = evals[-last_evals:]
    first90 = next((e for e in evals if e["success_rate"] >= 0.9), None)
    return {
        "success": final["success_rate"], "collision_free": final["collision_free_success_rate"],
        "spl": final["spl"], "collisions": final["collisions"], "fell": final["fell"],
        "median_steps": final["median_steps_to_goal"],
        "last_evals": float(np.mean([e["success_rate"] for e in tail])) if tail else float("nan"),
        "last_evals_collision_free": float(np.mean([e.get("collision_free_success_rate", float("nan"))
                                                    for e in tail])) if tail else float("nan"),
        "best": best["success_rate"], "best_collision_free": best["collision_free_success_rate"],
        "best_frames": best["frames"], "evaluations": [e["success_rate"] for e in evals],
        "frames_to_90": first90["frames"] if first90 else float("nan"),
        "frames": summary["frames"], "wall": summary["wall_seconds"],
    }


def verdict(algorithm: str, layout: str, rows: dict[int, dict], reference: dict[int, dict] | None) -> str:
    """Whether every seed's final policy meets the target (and which seeds miss it)."""
    if algorithm in RELATIVE_TARGETS:
        if not reference:
            return f"needs {RELATIVE_TARGETS[algorithm]}'s runs"
        missed = [s for s, r in rows.items() if s in reference and r["success"] < reference[s]["success"]]
        compared = [s for s in rows if s in reference]
        if not compared:
            return f"no seed shared with {RELATIVE_TARGETS[algorithm]}"
        return (f">= {RELATIVE_TARGETS[algorithm]} on {len(compared)} seeds: met" if not missed else
                f"missed on seeds {', '.join(map(str, missed))}")
    target = TARGETS.get((algorithm, layout))
    if target is None:
        return "report"
    success, free = target
    missed = [s for s, r in rows.items() if r["success"] < success or (free is not None and r["collision_free"] < free)]
    goal = f">= {success:.0%}" + (f" / {free:.0%}" if free is not None else "")
    if missed:
        return f"{goal}: missed on seeds " + ", ".join(
            f"{s} ({rows[s]['success']:.0%} / {rows[s]['collision_free']:.0%})" for s in missed)
    return f"{goal}: met on {len(rows)} seeds"


def _pct(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{x:.0%}"


def _num(x: float, spec: str) -> str:
    return "-" if not np.isfinite(x) else format(x, spec)


def _ci(values: list[float], percent: bool = True, digits: int = 2) -> str:
    ci = bootstrap_mean_ci(values)
    if not np.isfinite(ci["mean"]):
        return "-"
    show = _pct if percent else (lambda v: f"{v:.{digits}f}")
    return show(ci["mean"]) + ("" if ci["n"] < 2 else f" [{show(ci['ci_low'])}, {show(ci['ci_high'])}]")


def tables(cfg: LearningConfig, done: dict[tuple[str, str], dict[int, dict]]) -> str:
    lines = ["| algorithm | maze | seeds | final success | final collision-free | last "
             f"{cfg.last_evals} evals | best checkpoint | collisions/ep | SPL | target (every seed, final) |",
             "|" + "---|" * 10]
    for (algorithm, layout), rows in done.items():
        values = list(rows.values())
        reference = done.get((RELATIVE_TARGETS.get(algorithm, ""), layout))
        lines.append(
            f"| {algorithm} | {layout} | {len(rows)} | {_ci([r['success'] for r in values])} | "
            f"{_ci([r['collision_free'] for r in values])} | {_ci([r['last_evals'] for r in values])} | "
            f"{_ci([r['best'] for r in values])} | {_ci([r['collisions'] for r in values], False)} | "
            f"{_ci([r['spl'] for r in values], False)} | {verdict(algorithm, layout, rows, reference)} |")
    lines += ["", "| algorithm | maze | seed | final success | collision-free | SPL | collisions/ep | falls/ep | "
              "median steps | periodic evaluations | best (collision-free) | kframes to 90% | frames | wall (s) |",
              "|" + "---|" * 14]
    for (algorithm, layout), rows in done.items():
        for seed, r in sorted(rows.items()):
            evals = " ".join(f"{e * 100:.0f}" for e in r["evaluations"])
            lines.append(
                f"| {algorithm} | {layout} | {seed} | {_pct(r['success'])} | {_pct(r['collision_free'])} | "
                f"{r['spl']:.2f} | {r['collisions']:.2f} | {r['fell']:.2f} | "
                f"{_num(r['median_steps'], '.0f')} | {evals} | "
                f"{_pct(r['best'])} ({_pct(r['best_collision_free'])}) | {_num(r['frames_to_90'] / 1000, '.0f')} | "
                f"{r['frames']} | {r['wall']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str]) -> None:
    cfg = parse_cli(LearningConfig(), argv)
    if cfg.train:
        study = StudyConfig(algorithms=cfg.algorithms, layouts=cfg.layouts, seeds=cfg.seeds,
                            total_frames=cfg.total_frames, workers=cfg.workers, out=cfg.out, overrides=cfg.overrides)
        run_study(study, argv=["benchmarks/learning.py", *argv])
    done: dict[tuple[str, str], dict[int, dict]] = {}
    missing = []
    for algorithm in cfg.algorithms:
        for layout in cfg.layouts:
            for seed in range(cfg.seeds):
                run_dir = Path(cfg.out) / run_name(algorithm, layout, seed)
                if not (run_dir / "summary.json").exists():
                    missing.append(run_dir.name)
                    continue
                row = run_row(run_dir, cfg.episodes, cfg.last_evals)
                done.setdefault((algorithm, layout_name(layout)), {})[seed] = row
                print(f"{run_dir.name}: final {row['success']:.0%} ({row['collision_free']:.0%} collision-free), "
                      f"best {row['best']:.0%}, periodic {' '.join(f'{e:.0%}' for e in row['evaluations'])}",
                      flush=True)
    table = tables(cfg, done)
    print(table)
    if missing:
        print(f"not finished: {', '.join(missing)}")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "learning.json").write_text(json.dumps(
        {f"{a}/{lay}": {str(s): r for s, r in rows.items()} for (a, lay), rows in done.items()}, indent=1))
    (out / "learning.md").write_text(
        f"Command: `python benchmarks/learning.py {' '.join(argv)}`\n\n"
        f"Each run's final policy (`last.pt`) over {cfg.episodes} greedy episodes from the fixed start "
        f"(`guidedog eval RUN episodes={cfg.episodes}`), the mean of its last {cfg.last_evals} periodic "
        f"evaluations (10 episodes each) and its best checkpoint over {cfg.episodes} episodes; means over seeds "
        f"with percentile-bootstrap 95% CIs.\n\n{table}\n"
        + (f"\nNot finished: {', '.join(missing)}\n" if missing else ""))


if __name__ == "__main__":
    main(sys.argv[1:])
