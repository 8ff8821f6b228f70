"""The ``guidedog`` command: train, evaluate, render, study, bench, mazes.

    guidedog train ALGO [key=value ...]                 # as a recipe; `guidedog train ppo --help` lists the keys
    guidedog eval RUN_DIR [checkpoint=last|best] [episodes=100] [layout=NAME|FILE] [seed=N] [handler=on] [shield=on]
    guidedog render RUN_DIR [out=episode.mp4] [checkpoint=last|best] [layout=NAME|FILE] [seed=N]
    guidedog study [key=value ...]                      # as recipes/compare.py
    guidedog bench NAME [args ...]                      # benchmarks/NAME.py of a source checkout
    guidedog mazes export [set=heldout_static|heldout_dynamic|stream] [count=N] [out=DIR] [pictures=true]
    guidedog mazes show [seed=N] [count=N] [out=FILE.png] [pedestrians=K ...]   # a picture of generated mazes

Every error caused by the input is one line, ``error: ...``, and exit status 1 (``GUIDEDOG_DEBUG=1``: traceback).
"""

from __future__ import annotations

import runpy
import sys
from dataclasses import dataclass, fields
from pathlib import Path

from guidedog.config import Validated, apply_overrides, help_text, option
from guidedog.errors import one_line_errors

COMMANDS = ("train", "eval", "render", "study", "bench", "mazes")


@dataclass
class EvalConfig(Validated):
    checkpoint: str = option("last", "last (the final policy: what counts) | best (best periodic evaluation) | "
                                     "frames_<N> (a run with snapshots=true: its policy at N frames)")
    episodes: int = option(100, "greedy episodes from the fixed start", minimum=1)
    layout: str = option("", "built-in layout name or text-map file (default: the run's own), or a held-out set "
                             "(heldout_static, heldout_dynamic): one episode on each of its mazes, episodes of them")
    seed: int = option(-1, "env seed (-1: the run's seed + 20000, streams training never used)")
    num_envs: int = option(25, "robots evaluated at once", minimum=1)
    body: str = option("", "the walker evaluated: quadruped | fast (default: the run's eval_body, the quadruped "
                                "unless it said otherwise)",
                       choices=("", "quadruped", "fast"))
    handler: str = option("", "on: the handler walks behind the dog (a policy trained without one keeps its "
                              "observation; docs/handler.md) | off | empty: the run's own", choices=("", "on", "off"))
    shield: str = option("", "on: the handler shield replaces macros whose predicted handler path meets a "
                             "pedestrian or a wall (guidedog.envs.shield; needs the handler) | off | empty: the "
                             "run's own", choices=("", "on", "off"))


@dataclass
class RenderConfig(Validated):
    out: str = option("episode.mp4", "video file: .mp4 (imageio-ffmpeg) or .gif")
    checkpoint: str = option("last", "last | best | frames_<N> (a snapshot)")
    layout: str = option("", "built-in layout name or text-map file (default: the run's own)")
    seed: int = option(-1, "env seed (-1: the run's seed + 20000)")
    size: int = option(320, "frame width and height in pixels", minimum=16)
    handler: str = option("", "on: the handler walks behind the dog | off | empty: the run's own",
                          choices=("", "on", "off"))


def _parse(defaults, argv: list[str]):
    if any(a in ("-h", "--help", "help") for a in argv):
        print(help_text(defaults))
        raise SystemExit(0)
    return apply_overrides(defaults, argv)


def _positional(argv: list[str], usage: str) -> tuple[str, list[str]]:
    """The command's first argument (not a key=value or an option) and the rest; else a usage error."""
    if not argv or "=" in argv[0] or argv[0].startswith("-"):
        raise ValueError(f"usage: {usage}")
    return argv[0], argv[1:]


def _run_dir(argv: list[str], command: str) -> tuple[str, list[str]]:
    return _positional(argv, f"guidedog {command} RUN_DIR [key=value ...] (see guidedog {command} --help)")


def cmd_train(argv: list[str]) -> None:
    from guidedog.algorithms import get_algorithm
    from guidedog.training import train_from_cli

    name, rest = _positional(argv, "guidedog train ALGO [key=value ...]; ALGO is one of the registered algorithms")
    train_from_cli(get_algorithm(name).default_config(), rest)


def cmd_eval(argv: list[str]) -> None:
    from guidedog.envs.mazes import HELDOUT_SETS
    from guidedog.training.evaluation import evaluate_run, evaluate_set

    if argv and argv[0] in ("-h", "--help"):
        _parse(EvalConfig(), argv)
    run_dir, rest = _run_dir(argv, "eval")
    cfg = _parse(EvalConfig(), rest)
    handler, shield = ({"": None, "on": True, "off": False}[v] for v in (cfg.handler, cfg.shield))
    if cfg.layout in HELDOUT_SETS:  # one episode on each of its mazes (episodes: how many mazes)
        r = evaluate_set(run_dir, cfg.layout, cfg.checkpoint, cfg.episodes, None if cfg.seed < 0 else cfg.seed,
                         cfg.body or None, handler, shield=shield)
    else:
        r = evaluate_run(run_dir, cfg.checkpoint, cfg.episodes, cfg.layout or None,
                         None if cfg.seed < 0 else cfg.seed, cfg.num_envs, cfg.body or None, handler, shield)
    rows = [("run", r["run_dir"]), ("algorithm", r["algorithm"]), ("trained on", r["trained_on"]),
            ("evaluated on", f"{r['layout']} ({r['body']}{', handler' if r.get('handler') else ''}"
                             f"{', shield' if r.get('shield') else ''})"),
            ("checkpoint", f"{r['checkpoint']} ({r['frames']} frames)"),
            ("episodes", r["episodes"]), ("success", f"{r['success_rate']:.1%}"),
            ("collision-free success", f"{r['collision_free_success_rate']:.1%}"),
            *([("team success", f"{r['team_success_rate']:.1%}"),
               ("handler arrived (dog at the goal)", f"{r['handler_arrival_rate']:.1%}"),
               ("handler collisions / episode", f"{r['handler_collisions']:.2f}"),
               ("near misses / episode", f"{r['near_misses']:.2f}"),
               ("handler min clearance", f"{r['handler_min_clearance']:.3f} m"),
               ("handler smoothness", f"{r['handler_smoothness']:.2f} rad/m"),
               ("peak tension", f"{r['peak_tension']:.3f} m")] if "team_success_rate" in r else []),
            ("SPL", f"{r['spl']:.3f}"),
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
    run = load_run(run_dir, cfg.checkpoint, cfg.layout or None, None if cfg.seed < 0 else cfg.seed,
                   handler={"": None, "on": True, "off": False}[cfg.handler])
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


@dataclass
class _MazeKnobKeys(Validated):
    """The knobs of guidedog.envs.mazes.generate (MazeKnobs) as keys."""

    size: int = option(20, "maze extent in cells, outer wall included (square; <= 20, walled in when smaller)",
                       minimum=1)
    corridor_width: int = option(2, "cells per corridor lane (>= 2)", minimum=2)
    max_rooms: int = option(3, "labmaze rooms (at most)", minimum=0)
    room_min_size: int = option(3, "smallest room in labmaze units (3: two lanes, 5 cells)", minimum=3)
    room_max_size: int = option(5, "largest room in labmaze units", minimum=3)
    dead_ends: str = option("keep", "keep | fill (dead-end corridors become wall) | open (knocked through)",
                            choices=("keep", "fill", "open"))
    extra_connections: float = option(0.0, "labmaze's probability of extra doors between regions (loops)",
                                      minimum=0.0)
    pedestrians: int = option(0, "pedestrian loops crossing the route", minimum=0)
    pedestrian_speed: tuple[float, float] = option((0.5, 1.2), "pedestrian speeds are drawn within (lo, hi) m/s")
    min_distance: float = option(6.0, "metres (geodesic) between start and goal", minimum=0.0)
    retries: int = option(20, "labmaze mazes tried per layout before giving up", minimum=1)


@dataclass
class _MazesExportKeys(Validated):
    set: str = option("heldout_static", "heldout_static | heldout_dynamic (fixed knobs) | stream (the training "
                      "stream, with the knobs below)", choices=("heldout_static", "heldout_dynamic", "stream"))
    count: int = option(0, "layouts to write (0: the whole held-out set; the stream needs a count)", minimum=0)
    out: str = option("mazes", "folder for <name>.txt (a text map for layout=FILE), <name>.png and index.csv")
    pictures: bool = option(False, "also a PNG picture per layout")
    seed: int = option(0, "the training stream's seed (set=stream)", minimum=0)
    overwrite: bool = option(False, "replace files already in out")


@dataclass
class _MazesShowKeys(Validated):
    seed: int = option(0, "set=seeds: the first maze seed (generate(seed + i)); set=stream: the stream's seed",
                       minimum=0)
    set: str = option("seeds", "seeds | stream | heldout_static | heldout_dynamic (its first count layouts)",
                      choices=("seeds", "stream", "heldout_static", "heldout_dynamic"))
    count: int = option(1, "mazes in the picture", minimum=1)
    cols: int = option(4, "mazes per row", minimum=1)
    out: str = option("maze.png", "PNG file")


# base classes list their fields last-first: the command's own keys come before the generator's knobs
@dataclass
class MazesExportConfig(_MazeKnobKeys, _MazesExportKeys):
    pass


@dataclass
class MazesShowConfig(_MazeKnobKeys, _MazesShowKeys):
    pass


def cmd_mazes(argv: list[str]) -> None:
    from guidedog.envs import mazes

    actions = {"export": MazesExportConfig, "show": MazesShowConfig}
    if not argv or argv[0] not in actions:
        if argv and argv[0] in ("-h", "--help", "help"):
            print("\n".join(line.strip() for line in __doc__.splitlines() if "guidedog mazes" in line))
            raise SystemExit(0)
        raise ValueError("usage: guidedog mazes export|show [key=value ...] (see guidedog mazes export --help)")
    cfg = _parse(actions[argv[0]](), argv[1:])
    values = {f.name: getattr(cfg, f.name) for f in fields(_MazeKnobKeys)}
    knob_set = mazes.MazeKnobs(**values)
    knobs = knob_set.changed() | ({"retries": cfg.retries} if cfg.retries != mazes.MazeKnobs().retries else {})
    if argv[0] == "export":
        items = mazes.layouts_of(cfg.set, cfg.count or None, cfg.seed, **knobs)
        paths = mazes.export(items, cfg.out, pictures=cfg.pictures, overwrite=cfg.overwrite)
        extra = " and pictures" if cfg.pictures else ""
        print(f"{cfg.out}: {len(paths)} text maps of {cfg.set}{extra}, index.csv (e.g. layout={paths[0]})")
        return
    if Path(cfg.out).suffix.lower() != ".png":
        raise ValueError(f"out must end in .png, got {cfg.out!r}")
    if cfg.set == "seeds":
        layouts = [mazes.generate(cfg.seed + i, **knobs) for i in range(cfg.count)]
    else:
        layouts = [layout for _, layout in mazes.layouts_of(cfg.set, cfg.count, cfg.seed, **knobs)]
    path = mazes.draw_grid(layouts, cfg.out, cols=cfg.cols)
    print(f"{path}: {', '.join(layout.name for layout in layouts)}")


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
