"""The handler's table (issue 16): train seeds of the handler recipe, score each final policy with the handler,
and the baseline: a policy trained without a handler, evaluated with one.

    python benchmarks/handler.py [--seeds 3] [--episodes 100] [--out runs/handler] [--warmup-frames 600000]
        [--baseline runs/ppo_dynamic_s0 ...] [--recipe recipes/ppo_handler.py] [--set key=value ...]
        [--finetune-set key=value ...]

Each seed trains in two stages (recipes/ppo_handler.py says why): ``<recipe>_s<seed>_warmup``, the recipe with the
handler's reward terms at 0, no ``end_on``, no averaging and ppo_dynamic's learner (``WARMUP_LEARNER``) for
``--warmup-frames`` macro-steps, then ``<recipe>_s<seed>``, the recipe (its handler-aware reward, its learner)
from the warm-up's final weights (``init_from``), ``--finetune-set`` on top; ``--warmup-frames 0``: one stage.
``--only SEED ...`` trains and scores just those seeds (workers side by side); a call without it reads them back.
Resumable: a run that finished (``summary.json``) is kept, one with a checkpoint is resumed, one without is
started again; evaluations already written are read back (``<run>/eval/handler_benchmark.json``, and
``<out>/baseline.json``). Each run's final policy (``last.pt``) plays
``--episodes`` greedy episodes of its own maze (built-in ``dynamic``) from the fixed start with the handler
(``guidedog eval``'s function). The baseline rows evaluate each ``--baseline`` run (default ``runs/ppo_dynamic_s0``,
trained by ``recipes/ppo_dynamic.py`` without a handler) the same way, with the handler
(``guidedog eval RUN handler=on``: its observation unchanged) and without. Prints, per row: success, collision-free
success, team success, handler collisions and near misses per episode, the handler's minimum clearance, heading
change per metre and peak tension, each the mean over seeds with a percentile-bootstrap 95% CI
(``guidedog.analysis.statistics.iqm_ci``: for up to 3 seeds the IQM is the mean); writes the table to
``<out>/handler.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from guidedog.algorithms.common import HANDLER_REWARD_KEYS  # noqa: E402
from guidedog.analysis.processes import train_recipe  # noqa: E402
from guidedog.analysis.statistics import iqm_ci  # noqa: E402
from guidedog.training.evaluation import evaluate_run  # noqa: E402

METRICS = ("success_rate", "collision_free_success_rate", "team_success_rate", "handler_arrival_rate",
           "handler_collisions", "near_misses",
           "handler_min_clearance", "handler_smoothness", "peak_tension")

# the warm-up's learner, ppo_dynamic's (before --set): it learns the maze with the handler in tow in 600k frames;
# the fine-tune's is the recipe's own (recipes/ppo_handler.py: a bigger one, for longer)
WARMUP_LEARNER = ("num_envs=64", "frames_per_batch=2048", "epochs=4", "minibatch_size=256")


def cached(path: Path, key: str, compute) -> dict:
    """``compute()`` once, kept under ``key`` in the JSON file ``path``."""
    done = json.loads(path.read_text()) if path.is_file() else {}
    if key not in done:
        done[key] = {k: v for k, v in compute().items() if k in METRICS or k in ("episodes", "frames", "run_dir")}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(done, indent=2, default=float) + "\n")
    return done[key]


def _fmt(metric: str, value: float) -> str:
    if metric.endswith("rate"):
        return f"{100 * value:.1f}%"  # one decimal: a mean of 3 seeds at 89.7% is not 90%
    return f"{value:.3f}" if metric in ("handler_min_clearance", "peak_tension") else f"{value:.2f}"


def table(rows: dict[str, list[dict]]) -> str:
    head = "| row | seeds | " + " | ".join(METRICS) + " |\n|" + "---|" * (len(METRICS) + 2) + "\n"
    lines = []
    for name, results in rows.items():
        cells = []
        for m in METRICS:
            ci = iqm_ci([r.get(m, float("nan")) for r in results], reps=10_000)
            if ci["n"] == 0:
                cells.append("-")
                continue
            lo, hi = ci["ci_low"], ci["ci_high"]
            cells.append(_fmt(m, ci["iqm"]) + ("" if ci["n"] < 2 else f" [{_fmt(m, lo)}, {_fmt(m, hi)}]"))
        lines.append(f"| {name} | {len(results)} | " + " | ".join(cells) + " |")
    return head + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recipe", default="recipes/ppo_handler.py")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--out", default="runs/handler")
    parser.add_argument("--baseline", nargs="*", default=["runs/ppo_dynamic_s0"],
                        help="runs trained without a handler, evaluated with one (none: no baseline rows)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides for every run")
    parser.add_argument("--finetune-set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="overrides for the second stage only (after --set), e.g. end_on=[handler_collision]")
    parser.add_argument("--only", type=int, nargs="*", default=None, metavar="SEED",
                        help="train and score only these of the seeds (parallel workers; a later call without it "
                             "reads their results back)")
    parser.add_argument("--warmup-frames", type=int, default=600_000,
                        help="macro-steps of the first stage, without the handler's reward terms (0: none)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    name = Path(args.recipe).stem
    rows: dict[str, list[dict]] = {}
    for seed in range(args.seeds):
        if args.only is not None and seed not in args.only:
            continue
        run_dir = out / f"{name}_s{seed}"
        start = []
        if args.warmup_frames > 0:
            warmup = out / f"{name}_s{seed}_warmup"
            # the warm-up's own final weights start the fine-tune: no averaging there
            off = [f"{key}=0" for key in HANDLER_REWARD_KEYS] + ["end_on=[]", "average_from=0"]
            train_recipe(args.recipe, warmup, seed,
                         [*WARMUP_LEARNER, *args.set, *off, f"total_frames={args.warmup_frames}"])
            start = [f"init_from={warmup}"]
        train_recipe(args.recipe, run_dir, seed, [*args.set, *args.finetune_set, *start])
        result = cached(run_dir / "eval" / "handler_benchmark.json", f"last_{args.episodes}",
                        lambda run_dir=run_dir: evaluate_run(run_dir, "last", args.episodes))
        rows.setdefault(f"{name} (handler on, handler-aware reward)", []).append(result)
    for base in args.baseline:
        if not (Path(base) / "checkpoints" / "last.pt").is_file():
            print(f"(no baseline: {base} has no checkpoints/last.pt; train it with python recipes/ppo_dynamic.py)")
            continue
        for handler, label in ((True, "with the handler"), (False, "without the handler")):
            result = cached(out / "baseline.json", f"{base}:{handler}:{args.episodes}",
                            lambda base=base, handler=handler: evaluate_run(base, "last", args.episodes,
                                                                            handler=handler or None))
            rows.setdefault(f"baseline: {Path(base).name} (trained without a handler), evaluated {label}",
                            []).append(result)
    text = table(rows)
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    (out / "handler.md").write_text(f"`python benchmarks/handler.py {' '.join(argv or sys.argv[1:])}`\n\n{text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
