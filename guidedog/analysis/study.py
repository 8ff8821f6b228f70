"""The comparison study as a library: algorithms x layouts x seeds, run in parallel processes, then analysed.

>>> from guidedog.analysis.study import StudyConfig, run_study
>>> result = run_study(StudyConfig(algorithms=["q", "dqn"], layouts=["simple"], seeds=3, total_frames=50_000))

Every run is ``guidedog.training.train`` in its own fresh interpreter (``workers`` at a time, one torch thread
each) writing ``<out>/<algorithm>_<layout>_s<seed>/``. Why processes rather than threads or a pool: the loops are
CPU-bound Python, and one run that crashes (even in C) must not take the others down. The study is resumable: a
run folder with summary.json is finished and skipped; one without it was interrupted and goes on from its last
checkpoint (``resume=``; bit for bit for single-process runs, docs/reliability.md), unless it failed (error.txt)
or was saved with another config: then it is deleted and started again (runs are seeded, so a restart reproduces
what the lost one would have done); a failure writes the traceback to the run folder's error.txt and the other
runs go on. Then the analysis (statistics.json), the
figures (figures/) and the report (report.md, report.html) are built from whatever runs finished.

``backend=ray`` dispatches the same per-run process as one Ray task each (:mod:`guidedog.analysis.ray_backend`,
imported only then): on a Ray started on this machine or on a cluster (``address=``), ``cpus_per_run`` CPUs
reserved per run, and a run whose worker dies retried (``max_retries``) from its last checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from guidedog.algorithms import available, get_algorithm
from guidedog.analysis.figures import make_figures
from guidedog.analysis.processes import _child, execute, prepare, record_failure
from guidedog.analysis.report import write_report
from guidedog.analysis.statistics import analyse
from guidedog.config import ConfigError, Validated, apply_overrides, option, to_dict, unrecorded_values
from guidedog.logging import to_jsonable

IGNORED_KEYS = ("run_dir", "progress", "resume")  # config keys that do not change what a run computes
BACKENDS = ("local", "ray")


class StudyError(ValueError):
    """A study that cannot start (unknown algorithm, bad override, a finished run with another config)."""


@dataclass
class StudyConfig(Validated):
    """The grid, the budget per run, where the study lives and what runs it (local processes or Ray)."""

    algorithms: list[str] = option(["q", "dqn", "ppo"], "registered algorithm names")
    layouts: list[str] = option(["simple", "dynamic"], "built-in layout names or paths to text maps")
    seeds: int = option(5, "runs per (algorithm, layout), seeded 0 .. seeds-1")
    total_frames: int = option(0, "frame budget per run; 0: each algorithm's default (what its recipe trains); "
                                  "with episodes > 0 a cap")
    episodes: int = option(0, "episode budget per run, passed as max_episodes (0: frames only)")
    workers: int = option(2, "runs trained at the same time, one process and one torch thread each")
    out: str = option("runs/study", "study folder: one folder per run, study.json, figures/, report.*")
    overrides: list[str] = option([], "key=value applied to every run's config; algo.key=value to one algorithm's")
    last_episodes: int = option(100, "statistics over each run's last K episodes (0: the whole run)")
    window: int = option(50, "moving-average window of the figures, in episodes")
    bootstrap: int = option(2000, "bootstrap resamples for the IQM and probability-of-improvement CIs")
    formats: list[str] = option(["png", "svg"], "figure file formats")
    report_only: bool = option(False, "train nothing: rebuild statistics, figures and report from the folder")
    backend: str = option("local", "local: processes on this machine | ray: one Ray task per run (pip install -e "
                                   ".[ray]; docs/scale.md)", choices=BACKENDS)
    address: str = option("", "backend=ray: '' starts Ray here with workers x cpus_per_run CPUs; auto: the running "
                              "cluster; ray://HOST:PORT (Ray Client) or HOST:PORT (the head's GCS)")
    cpus_per_run: int = option(1, "backend=ray: CPUs each run reserves", minimum=1)
    max_retries: int = option(2, "backend=ray: retries of a run whose worker or process died (it resumes from its "
                                 "last checkpoint)", minimum=0)


# ---------------------------------------------------------------------------------------------------- planning
def run_name(algorithm: str, layout: str, seed: int) -> str:
    return f"{algorithm}_{layout_name(layout)}_s{seed}"


def layout_name(layout: str) -> str:
    """A built-in name as is; a map file by its stem (so folder names stay flat)."""
    return Path(layout).stem if ("/" in layout or layout.endswith(".txt")) else layout


def split_overrides(items: list[str]) -> list[str]:
    """Re-join ``key=[a,b]`` values that the list parser split at their commas (``hidden=[256`` + ``256]``)."""
    out: list[str] = []
    for item in items:
        if "=" not in item and out:
            out[-1] += "," + item
        else:
            out.append(item)
    return out


def overrides_for(cfg: StudyConfig, algorithm: str, layout: str, seed: int) -> list[str]:
    """The ``key=value`` list that makes one run's config from its algorithm's defaults."""
    mine = []
    for item in split_overrides(list(cfg.overrides)):
        key, _, value = item.partition("=")
        scope, dot, rest = key.partition(".")
        if dot:
            if scope == algorithm:
                mine.append(f"{rest}={value}")
        else:
            mine.append(item)
    run = [f"layout={layout}", f"seed={seed}", f"max_episodes={max(cfg.episodes, 0)}",
           f"run_dir={Path(cfg.out) / run_name(algorithm, layout, seed)}", "progress=false"]
    if cfg.total_frames > 0:
        run.insert(2, f"total_frames={cfg.total_frames}")
    return [*mine, *run]


def plan(cfg: StudyConfig) -> list[dict]:
    """Every run of the grid with its resolved config, validated before anything is launched."""
    known = available()
    unknown = [a for a in cfg.algorithms if a not in known]
    if unknown:
        raise StudyError(f"unknown algorithm(s) {unknown}; registered: {', '.join(known)}")
    if not cfg.algorithms or not cfg.layouts or cfg.seeds < 1:
        raise StudyError("a study needs at least one algorithm, one layout and seeds >= 1")
    if cfg.workers < 1:
        raise StudyError("workers must be at least 1")
    scopes = {item.partition("=")[0].partition(".")[0] for item in cfg.overrides if "." in item.partition("=")[0]}
    stray = sorted(scopes - set(known))
    if stray:
        raise StudyError(f"override scope(s) {stray} name no registered algorithm (algo.key=value)")
    runs = []
    for algorithm in cfg.algorithms:
        for layout in cfg.layouts:
            for seed in range(cfg.seeds):
                args = overrides_for(cfg, algorithm, layout, seed)
                try:
                    config = apply_overrides(get_algorithm(algorithm).default_config(), args)
                except ConfigError as e:
                    raise StudyError(f"{run_name(algorithm, layout, seed)}: {e} (from overrides={cfg.overrides})")\
                        from None
                runs.append({"name": run_name(algorithm, layout, seed), "algorithm": algorithm, "layout": layout,
                             "seed": seed, "args": args, "config": to_dict(config),
                             "dir": Path(cfg.out) / run_name(algorithm, layout, seed)})
    return runs


def _config_differences(expected: dict, saved: dict, defaults: dict | None = None) -> list[str]:
    """``key: saved -> expected`` for every key that differs. A key the saved config lacks is no difference when
    the study asks for what that run did (``defaults``: the key's legacy value or default, what loading the run
    gives it): a key added to the library since that run trained must not orphan every finished run, nor pass
    one that trained otherwise (PPO's ``end_on`` default is a collision; a run saved before the key had none)."""
    defaults = defaults or {}
    keys = sorted((set(expected) | set(saved)) - set(IGNORED_KEYS))
    return [f"{k}: {saved.get(k)!r} -> {expected.get(k)!r}" for k in keys if expected.get(k) != saved.get(k)
            and not (k not in saved and k in defaults and expected.get(k) == defaults[k])]


def _saved_differences(run: dict) -> list[str] | None:
    """How the config saved in ``run``'s folder differs from the planned one (``[]``: it is that run); None when
    the folder holds no readable config.json."""
    try:
        saved = json.loads((run["dir"] / "config.json").read_text())
    except (OSError, ValueError):
        return None
    defaults = json.loads(json.dumps(unrecorded_values(get_algorithm(run["algorithm"]).config_cls)))
    return _config_differences(json.loads(json.dumps(run["config"])), saved, defaults)


def check_finished(runs: list[dict]) -> None:
    """A finished run trained with another config than the study now asks for would be silently reused: refuse."""
    for run in runs:
        if not (run["dir"] / "summary.json").exists():
            continue
        diff = _saved_differences(run)
        if diff:
            raise StudyError(f"finished run {run['dir']} was trained with another config ({'; '.join(diff)}); "
                             "use another out= or delete that run folder")


def mark_resumable(runs: list[dict], log=print) -> None:
    """``run["resume"] = True`` for each interrupted run (a folder without summary.json) that can go on from its
    last checkpoint: its saved config is the planned one and it left no error.txt (a run that failed in its process
    would fail the same way again, and a checkpoint may be what failed). Any other unfinished folder starts again."""
    for run in runs:
        folder = run["dir"]
        if (folder / "summary.json").exists() or not folder.exists():
            continue
        diff = _saved_differences(run)
        if diff:
            log(f"{run['name']}: its folder was trained with another config ({'; '.join(diff)}); starting it again")
        run["resume"] = diff == [] and not (folder / "error.txt").exists()


# ---------------------------------------------------------------------------------------------------- study
def command_line(cfg: StudyConfig) -> str:
    """The recipe command that reproduces ``cfg`` (the keys that differ from the defaults)."""
    default = StudyConfig()
    args = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.name == "report_only" or value == getattr(default, f.name):
            continue
        text = f"[{','.join(map(str, value))}]" if isinstance(value, list | tuple) else str(value).lower() \
            if isinstance(value, bool) else str(value)
        args.append(f"{f.name}={text}")
    return shlex.join(["python", "recipes/compare.py", *args])


def _command(cfg: StudyConfig, argv: list[str] | None) -> str:
    """``argv``: the recipe's arguments, or a script's ``[script.py, *arguments]``; None: a library call."""
    if argv is None:
        return f"run_study({cfg!r}) called from {shlex.join(sys.argv)}"
    if argv and argv[0].endswith(".py"):
        return shlex.join(["python", *argv])
    return shlex.join(["python", "recipes/compare.py", *argv])


def save_study(cfg: StudyConfig, runs: list[dict], argv: list[str] | None) -> dict:
    """out/study.json: the study config, the command that produced it and each run's resolved config."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {
        "config": to_dict(cfg),
        "command": _command(cfg, argv),
        "reproduce": command_line(cfg),
        "python": sys.version.split()[0],
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        "runs": {r["name"]: r["config"] for r in runs},
    }
    (out / "study.json").write_text(json.dumps(record, indent=2, default=str) + "\n")
    return record


def load_study(out: str | Path) -> dict | None:
    try:
        return json.loads((Path(out) / "study.json").read_text())
    except (OSError, ValueError):
        return None


def build_outputs(cfg: StudyConfig, log=print) -> dict:
    """statistics.json, figures/ and report.md / report.html from the runs in ``cfg.out``."""
    out = Path(cfg.out)
    analysis = analyse(out, last=cfg.last_episodes, reps=cfg.bootstrap, algorithms=cfg.algorithms)
    public = {k: v for k, v in analysis.items() if not k.startswith("_")}  # "_runs": the raw records, not JSON
    (out / "statistics.json").write_text(json.dumps(to_jsonable(public), indent=2, allow_nan=False) + "\n")
    figures = make_figures(out, analysis, window=cfg.window, formats=cfg.formats)
    paths = write_report(out, analysis=analysis, figures=figures)
    log(f"report: {paths['md']} and {paths['html']} ({len(figures)} figures in {out / 'figures'})")
    return {"analysis": analysis, "figures": figures, **paths}


def run_study(cfg: StudyConfig, argv: list[str] | None = None, log=print) -> dict:
    """Run (or resume) the study, then build the analysis, figures and report; returns
    ``{"runs": {skipped, continued, restarted, ran, failed}, "analysis", "figures", "md", "html"}``.

    ``argv`` is the command line saved into study.json: the recipe's arguments, or ``[script.py, *arguments]``
    for another script (None: a library call, recorded with the config's repr)."""
    out = Path(cfg.out)
    if cfg.report_only:
        if not out.is_dir():
            raise StudyError(f"report_only: no study folder {str(out)!r}")
        saved = load_study(out)
        if saved is not None:  # the grid's order and analysis settings come from the study that ran
            cfg = dataclasses.replace(cfg, algorithms=saved["config"].get("algorithms", cfg.algorithms))
        return {"runs": {}, **build_outputs(cfg, log)}
    runs = plan(cfg)
    check_finished(runs)
    mark_resumable(runs, log)
    if cfg.backend == "ray":  # Ray installed and the address reachable, before anything is written
        from guidedog.analysis.ray_backend import preflight

        preflight(cfg)
    save_study(cfg, runs, argv)
    where = f"{cfg.workers} at a time" if cfg.backend == "local" else \
        f"on Ray ({cfg.address or 'started here'}), {cfg.cpus_per_run} CPU(s) each"
    log(f"study {out}: {len(cfg.algorithms)} algorithm(s) x {len(cfg.layouts)} layout(s) x {cfg.seeds} seed(s) "
        f"= {len(runs)} runs, {where}")
    t0 = time.time()
    if cfg.backend == "ray":
        from guidedog.analysis.ray_backend import execute_ray  # only here: backend=local needs no Ray

        outcome = execute_ray(runs, cfg, log)
    else:
        outcome = execute(runs, cfg.workers, log)
    log(f"training: {len(outcome['ran'])} ran, {len(outcome['skipped'])} skipped, {len(outcome['failed'])} failed "
        f"in {time.time() - t0:.0f} s")
    return {"runs": outcome, **build_outputs(cfg, log)}


__all__ = ["BACKENDS", "StudyConfig", "StudyError", "_child", "build_outputs", "command_line", "execute", "load_study",
           "mark_resumable", "plan", "prepare", "record_failure", "run_name", "run_study"]
