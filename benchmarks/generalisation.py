"""Generalisation to mazes never trained on (issue 15): train seeds of a recipe, score each final policy.

    python benchmarks/generalisation.py [--recipe recipes/ppo_generalise.py] [--seeds 3] [--mazes 100]
        [--out runs/generalisation] [--bodies quadruped fast] [--set key=value ...]

Resumable: a seed whose run finished (``summary.json``) is kept, one with a checkpoint is resumed, one without is
started again; evaluations already written are read back. Each run's final policy (``last.pt``) is evaluated with
``guidedog eval``'s functions: one episode on each of the first ``--mazes`` mazes of ``heldout_dynamic`` and
``heldout_static``, on each of ``--bodies``, and 100 episodes (``--episodes``) of the built-in ``simple`` and
``dynamic`` maps from their fixed starts (zero-shot). Reference rows on the held-out sets: the scripted A* follower
(what following the route hint perfectly earns) and a uniformly random policy. Prints, per row: success,
collision-free success, SPL, collisions per episode, falls and median steps, as the mean over seeds with a
bootstrap 95% CI; writes the table to ``<out>/generalisation.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

import guidedog.envs as ge  # noqa: E402
from guidedog.analysis.processes import train_recipe  # noqa: E402
from guidedog.analysis.statistics import bootstrap_mean_ci  # noqa: E402
from guidedog.envs import BASIC_MACROS, mazes  # noqa: E402

METRICS = ("success_rate", "collision_free_success_rate", "spl", "collisions", "fell", "median_steps_to_goal")


def evaluations(run_dir: Path, count: int, bodies: list[str], episodes: int = 100) -> dict[str, dict]:
    """Row name -> metrics of this run's final policy (cached in ``<run_dir>/eval/generalisation.json``; an
    evaluation ``guidedog eval`` already wrote is read, not run again)."""
    from guidedog.training.evaluation import evaluate_run, evaluate_set, written_evaluation

    cache = run_dir / "eval" / "generalisation.json"
    done = json.loads(cache.read_text()) if cache.is_file() else {}
    for body in bodies:
        for name in ("heldout_dynamic", "heldout_static"):
            key = f"{name} ({body})"
            if key not in done:
                done[key] = written_evaluation(run_dir, name, "last", body, count) or {
                    k: v for k, v in evaluate_set(run_dir, name, "last", count, body=body).items() if k != "mazes"}
        for layout in ("simple", "dynamic"):
            key = f"{layout} zero-shot ({body})"
            if key not in done:
                done[key] = written_evaluation(run_dir, layout, "last", body, episodes) or evaluate_run(
                    run_dir, "last", episodes, layout, body=body)
        cache.parent.mkdir(exist_ok=True)
        cache.write_text(json.dumps(done, indent=2, default=float) + "\n")
    return done


def reference(policy: str, name: str, count: int, body: str = "quadruped") -> dict:
    """The scripted A* follower or a random policy on the set's mazes, one episode each (sidestep pedestrians)."""
    rows = []
    rng = np.random.default_rng(0)
    for k, maze in enumerate(mazes.heldout(name)[:count]):
        sim = ge.BatchedSimulator(maze, num_envs=1, seed=20_000 + k, body=body, pedestrian_avoidance="sidestep")
        follower = ge.RouteFollower(maze)
        obs, collisions, steps = sim.reset(), 0, 0
        while steps < sim.events_cfg.time_limit:
            steps += 1
            heading = np.arctan2(obs["heading"][:, 1], obs["heading"][:, 0])
            action = follower(obs["gps"], heading) if policy == "follower" else rng.integers(0, BASIC_MACROS, 1)
            obs = sim.step(np.asarray(action, dtype=np.int64))
            collisions += int(obs["collision"][0, 0])
            if obs["terminated"][0, 0] or obs["truncated"][0, 0]:
                break
        reached = bool(obs["reached_goal"][0, 0])
        rows.append({"success_rate": reached, "collision_free_success_rate": reached and collisions == 0,
                     "collisions": collisions, "fell": bool(obs["fell"][0, 0]), "steps": steps})
    success = np.array([r["success_rate"] for r in rows])
    steps = np.array([r["steps"] for r in rows])
    return {"success_rate": success.mean(), "spl": float("nan"),
            "collision_free_success_rate": np.mean([r["collision_free_success_rate"] for r in rows]),
            "collisions": np.mean([r["collisions"] for r in rows]), "fell": np.mean([r["fell"] for r in rows]),
            "median_steps_to_goal": float(np.median(steps[success])) if success.any() else float("nan")}


def _fmt(metric: str, value: float) -> str:
    if metric.endswith("rate"):
        return f"{100 * value:.0f}%"
    return f"{value:.2f}" if metric == "spl" else f"{value:.1f}"


def table(rows: dict[str, list[dict]]) -> str:
    head = "| row | seeds | " + " | ".join(METRICS) + " |\n|" + "---|" * (len(METRICS) + 2) + "\n"
    lines = []
    for name, results in rows.items():
        cells = []
        for m in METRICS:
            ci = bootstrap_mean_ci([r.get(m, float("nan")) for r in results])
            mean, lo, hi = ci["mean"], ci["ci_low"], ci["ci_high"]
            cells.append(_fmt(m, mean) + ("" if len(results) < 2 or not np.isfinite(lo)
                                          else f" [{_fmt(m, lo)}, {_fmt(m, hi)}]"))
        lines.append(f"| {name} | {len(results)} | " + " | ".join(cells) + " |")
    return head + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recipe", default="recipes/ppo_generalise.py")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--mazes", type=int, default=100)
    parser.add_argument("--out", default="runs/generalisation")
    parser.add_argument("--bodies", nargs="+", default=["quadruped", "fast"])
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides for every run")
    parser.add_argument("--episodes", type=int, default=100, help="episodes on simple and dynamic (zero-shot)")
    parser.add_argument("--no-references", action="store_true")
    args = parser.parse_args(argv)
    out = Path(args.out)
    name = Path(args.recipe).stem
    rows: dict[str, list[dict]] = {}
    for seed in range(args.seeds):
        run_dir = out / f"{name}_s{seed}"
        train_recipe(args.recipe, run_dir, seed, args.set)
        for row, metrics in evaluations(run_dir, args.mazes, args.bodies, args.episodes).items():
            rows.setdefault(f"{name}: {row}", []).append(metrics)
    if not args.no_references:
        for policy in ("follower", "random"):
            for set_name in ("heldout_dynamic", "heldout_static"):
                rows[f"{policy} ({set_name}, quadruped)"] = [reference(policy, set_name, args.mazes)]
    text = table(rows)
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    (out / "generalisation.md").write_text(f"`python benchmarks/generalisation.py {' '.join(argv or sys.argv[1:])}`"
                                           f"\n\n{text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
