"""The ``guidedog`` command: train, evaluate, render, study, bench.

    guidedog train ALGO [key=value ...]                 # as a recipe; `guidedog train ppo --help` lists the keys
    guidedog eval RUN_DIR [checkpoint=last|best] [episodes=100] [layout=NAME|FILE] [seed=N]
    guidedog render RUN_DIR [out=episode.mp4] [checkpoint=last|best] [layout=NAME|FILE] [seed=N]
    guidedog study [key=value ...]                      # as recipes/compare.py
    guidedog bench NAME [args ...]                      # benchmarks/NAME.py of a source checkout

Every error caused by the input is one line, ``error: ...``, and exit status 1 (``GUIDEDOG_DEBUG=1``: traceback).
"""

from __future__ import annotations

import runpy
import sys
from dataclasses import dataclass
from pathlib import Path

from guidedog.config import Validated, apply_overrides, help_text, option
from guidedog.errors import one_line_errors

COMMANDS = ("train", "eval", "render", "study", "bench")


@dataclass
class EvalConfig(Validated):
    checkpoint: str = option("last", "last (the final policy: what counts) | best (best periodic evaluation)",
                             choices=("last", "best"))
    episodes: int = option(100, "greedy episodes from the fixed start", minimum=1)
    layout: str = option("", "built-in layout name or text-map file (default: the run's own)")
    seed: int = option(-1, "env seed (-1: the run's seed + 20000, streams training never used)")
    num_envs: int = option(25, "robots evaluated at once", minimum=1)


@dataclass
class RenderConfig(Validated):
    out: str = option("episode.mp4", "video file: .mp4 (imageio-ffmpeg) or .gif")
    checkpoint: str = option("last", "last | best", choices=("last", "best"))
    layout: str = option("", "built-in layout name or text-map file (default: the run's own)")
    seed: int = option(-1, "env seed (-1: the run's seed + 20000)")
    size: int = option(320, "frame width and height in pixels", minimum=16)


def _parse(defaults, argv: list[str]):
    if any(a in ("-h", "--help", "help") for a in argv):
        print(help_text(defaults))
        raise SystemExit(0)
    return apply_overrides(defaults, argv)


def _run_dir(argv: list[str], command: str) -> tuple[str, list[str]]:
    if not argv or "=" in argv[0] or argv[0].startswith("-"):
        raise ValueError(f"usage: guidedog {command} RUN_DIR [key=value ...] (see guidedog {command} --help)")
    return argv[0], argv[1:]


def cmd_train(argv: list[str]) -> None:
    from guidedog.algorithms import get_algorithm
    from guidedog.training import train_from_cli

    if not argv or "=" in argv[0] or argv[0].startswith("-"):
        raise ValueError("usage: guidedog train ALGO [key=value ...]; ALGO is one of the registered algorithms")
    train_from_cli(get_algorithm(argv[0]).default_config(), argv[1:])


def cmd_eval(argv: list[str]) -> None:
    from guidedog.training.evaluation import evaluate_run

    if argv and argv[0] in ("-h", "--help"):
        _parse(EvalConfig(), argv)
    run_dir, rest = _run_dir(argv, "eval")
    cfg = _parse(EvalConfig(), rest)
    r = evaluate_run(run_dir, cfg.checkpoint, cfg.episodes, cfg.layout or None, None if cfg.seed < 0 else cfg.seed,
                     cfg.num_envs)
    rows = [("run", r["run_dir"]), ("algorithm", r["algorithm"]), ("trained on", r["trained_on"]),
            ("evaluated on", r["layout"]), ("checkpoint", f"{r['checkpoint']} ({r['frames']} frames)"),
            ("episodes", r["episodes"]), ("success", f"{r['success_rate']:.1%}"),
            ("collision-free success", f"{r['collision_free_success_rate']:.1%}"), ("SPL", f"{r['spl']:.3f}"),
            ("collisions / episode", f"{r['collisions']:.2f}"), ("falls / episode", f"{r['fell']:.2f}"),
            ("steps / episode", f"{r['steps']:.1f}"), ("median steps to goal", f"{r['median_steps_to_goal']:.0f}"),
            ("json", r["json"])]
    width = max(len(k) for k, _ in rows)
    print("\n".join(f"{k:<{width}}  {v}" for k, v in rows))


def cmd_render(argv: list[str]) -> None:
    from guidedog.training.evaluation import load_run
    from guidedog.training.media import greedy_episode, outcome, write_video

    if argv and argv[0] in ("-h", "--help"):
        _parse(RenderConfig(), argv)
    run_dir, rest = _run_dir(argv, "render")
    cfg = _parse(RenderConfig(), rest)
    if Path(cfg.out).suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"out must end in .mp4 or .gif, got {cfg.out!r}")
    run = load_run(run_dir, cfg.checkpoint, cfg.layout or None, None if cfg.seed < 0 else cfg.seed)
    try:
        _, frames, events = greedy_episode(run.env, run.parts.greedy, run.cfg.time_limit, render=True,
                                           size=cfg.size, every=1)
    finally:
        run.env.close()
    path = write_video(cfg.out, frames)
    print(f"{path}: {len(frames)} frames, {run.cfg.algorithm} on {run.layout.name} {outcome(events)}")


def cmd_study(argv: list[str]) -> None:
    from guidedog.analysis.study import StudyConfig, run_study

    run_study(_parse(StudyConfig(), argv), argv=argv)


def cmd_bench(argv: list[str]) -> None:
    folder = Path(__file__).resolve().parents[1] / "benchmarks"
    names = sorted(p.stem for p in folder.glob("*.py")) if folder.is_dir() else []
    if not names:
        raise ValueError("guidedog bench runs the scripts in benchmarks/ of a source checkout; none found here")
    if not argv or argv[0] not in names:
        raise ValueError(f"usage: guidedog bench NAME [args ...]; NAME is one of {', '.join(names)}")
    sys.argv = [str(folder / f"{argv[0]}.py"), *argv[1:]]
    runpy.run_path(sys.argv[0], run_name="__main__")


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(__doc__.strip())
        raise SystemExit(0 if argv else 2)
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        raise SystemExit(f"error: unknown command {command!r}; one of {', '.join(COMMANDS)} (guidedog --help)")
    with one_line_errors():
        globals()[f"cmd_{command}"](rest)


if __name__ == "__main__":
    main()
