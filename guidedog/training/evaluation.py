"""Greedy evaluation from the fixed start: the numbers that say whether a policy navigates."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from guidedog.algorithms import get_algorithm
from guidedog.envs import Layout, resolve_layout
from guidedog.logging import to_jsonable
from guidedog.logging.records import HANDLER_STATS, shortest_route, team_success
from guidedog.training.checkpoint import check_checkpoint_name, checkpoint_path, load_checkpoint
from guidedog.training.envs import EVAL_SEED_OFFSET, build_env, evaluation_body
from guidedog.training.run_folder import RunFolder, RunFolderError

EPISODE_KEYS = ("return", "steps", "collisions", "fell", "reached_goal", "timed_out", "diverged", "path_length",
                "min_clearance", "start_distance")
HANDLER_EPISODE_KEYS = HANDLER_STATS  # besides, in a world with the handler (EpisodeStatistics(handler=True))


def evaluate(env, policy, episodes: int, route_length: float, frames_hook=None) -> dict:
    """Run ``episodes`` greedy episodes (deterministic exploration) on ``env`` (a batched env whose reset
    distribution is the fixed start, with :class:`~guidedog.envs.EpisodeStatistics`).

    Sub-env ``i`` plays episodes ``i, i + N, ...``; each finished episode's statistics are kept. Returns
    success rate, collision-free success rate, SPL, mean and median steps (median over successes), collisions,
    falls and timeouts per episode, mean return; with the handler, team success and the handler's measures
    (:func:`summarise`). ``frames_hook(td)``, if given, sees every step's tensordict (e.g. to render a GIF).
    """
    return summarise(evaluate_episodes(env, policy, episodes, frames_hook), route_length)


def evaluate_episodes(env, policy, episodes: int, frames_hook=None) -> list[dict]:
    """The per-episode statistics of :func:`evaluate`'s greedy episodes, unaggregated: sub-env i plays episodes
    i, i + N, ... (N sub-envs), and the list is in that order (with ``episodes`` = N, row i is sub-env i's)."""
    n = env.batch_size[0]
    results: list[tuple[int, dict]] = []
    started = np.zeros(n, dtype=np.int64) + 1  # episodes begun per sub-env
    quota = np.array([len(range(i, episodes, n)) for i in range(n)])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        while len(results) < episodes:
            td = policy(td)
            stepped, td = env.step_and_maybe_reset(td)
            if frames_hook is not None:
                frames_hook(stepped)
            done = stepped["next", "done"].reshape(n).numpy()
            keys = EPISODE_KEYS + (HANDLER_EPISODE_KEYS if ("episode", "team_arrived") in stepped["next"].keys(True)
                                   else ())
            for i in np.flatnonzero(done):
                if started[i] <= quota[i]:
                    results.append((i + n * (started[i] - 1),
                                    {k: float(stepped["next", "episode", k][i].item()) for k in keys}))
                started[i] += 1
    return [row for _, row in sorted(results, key=lambda item: item[0])]


def summarise(results: list[dict], route_length: float) -> dict:
    """Aggregate per-episode statistics into the evaluation metrics; with the handler's statistics also
    ``team_success_rate`` (the dog at the goal, the handler near it then, no handler collision),
    ``handler_arrival_rate`` (the dog at the goal, the handler near it then, collisions or not), the handler's
    collisions and near misses per episode, its minimum clearance, path smoothness (rad/m) and peak tension
    (m), each a mean over episodes."""
    if not results:
        return {"episodes": 0}
    arr = {k: np.array([r[k] for r in results]) for k in EPISODE_KEYS}
    success = arr["reached_goal"] > 0.5
    shortest = shortest_route(arr["start_distance"], route_length)
    spl = success * shortest / np.maximum(shortest, arr["path_length"])
    collision_free = success & (arr["collisions"] == 0)
    return {
        "episodes": len(results),
        "success_rate": float(success.mean()),
        "collision_free_success_rate": float(collision_free.mean()),
        "spl": float(spl.mean()),
        "return": float(arr["return"].mean()),
        "steps": float(arr["steps"].mean()),
        "median_steps_to_goal": float(np.median(arr["steps"][success])) if success.any() else float("nan"),
        "collisions": float(arr["collisions"].mean()),
        "fell": float(arr["fell"].mean()),
        "timed_out": float(arr["timed_out"].mean()),
        "diverged": float(arr["diverged"].mean()),
        "min_clearance": float(arr["min_clearance"].mean()),
        **(_handler_summary(results, success) if HANDLER_EPISODE_KEYS[0] in results[0] else {}),
    }


def _handler_summary(results: list[dict], success: np.ndarray) -> dict:
    arr = {k: np.array([r[k] for r in results]) for k in HANDLER_EPISODE_KEYS}
    path = arr["handler_path_length"]
    smoothness = np.where(path > 0, arr["handler_turning"] / np.maximum(path, 1e-12), np.nan)
    return {
        "team_success_rate": float(team_success(success, arr["team_arrived"], arr["handler_collisions"]).mean()),
        # the dog at the goal with its handler near it, collisions or not: what team success lacks besides them
        "handler_arrival_rate": float((success & (arr["team_arrived"] > 0.5)).mean()),
        "handler_collisions": float(arr["handler_collisions"].mean()),
        "near_misses": float(arr["near_misses"].mean()),
        "handler_min_clearance": float(arr["handler_min_clearance"].mean()),
        "handler_smoothness": float(np.nanmean(smoothness)) if np.isfinite(smoothness).any() else float("nan"),
        "peak_tension": float(arr["peak_tension"].mean()),
    }


@dataclass
class LoadedRun:
    """A run's config and algorithm, its greedy policy restored from a checkpoint, on a fresh env."""

    cfg: object
    algorithm: object
    layout: object
    env: object
    parts: object
    state: dict
    seed: int


def evaluated_config(run_dir: str | Path, body: str | None = None):
    """A run's algorithm and saved config as its evaluations use it: ``body`` (default the run's ``eval_body``)
    as the walker, ``eval_body="same"``, so ``world_options`` and the file tag agree on what walks."""
    folder = RunFolder(run_dir)
    if not folder.config_path.is_file():
        raise RunFolderError(f"{str(run_dir)!r} is not a run folder (no config.json)")
    algorithm = get_algorithm(json.loads(folder.config_path.read_text()).get("algorithm", ""))
    cfg = folder.read_config(algorithm.config_cls)
    return algorithm, dataclasses.replace(cfg, body=body or evaluation_body(cfg), eval_body="same")


def load_run(run_dir: str | Path, checkpoint: str = "last", layout: str | None = None, seed: int | None = None,
             num_envs: int = 1, body: str | None = None, handler: bool | None = None,
             mazes: Sequence[Layout] | None = None, shield: bool | None = None) -> LoadedRun:
    """Rebuild a run's env (on ``layout``, default the run's own; any layout of the same grid, also one it never
    saw; with ``body``, default the run's ``eval_body``: the quadruped, also for a policy trained on the fast
    body) and parts from its ``config.json``, and load ``checkpoints/<checkpoint>.pt`` into them. ``seed``
    defaults to the run's seed + 20000: streams no training or periodic evaluation used. ``handler=True`` puts
    the handler (the run's own handler keys) in the world of a policy trained without one, its observation
    unchanged: how much the handler changes the task; ``False`` for a run trained with one is an error (its
    policy observes it). ``mazes`` (in place of ``layout`` and ``num_envs``): one sub-env per maze, sub-env i on
    ``mazes[i]`` (see :func:`~guidedog.training.envs.build_env`). ``shield`` (default the run's own) switches
    the handler shield (:mod:`guidedog.envs.shield`) on or off: the same policy, with or without it."""
    check_checkpoint_name(checkpoint)
    algorithm, cfg = evaluated_config(run_dir, body)
    folder = RunFolder(run_dir)
    if handler and not getattr(cfg, "handler", False):
        cfg = cfg.with_handler()
    elif handler is False and getattr(cfg, "handler", False):
        raise ValueError(f"{str(run_dir)!r} was trained with the handler and its policy observes it: evaluate it "
                         "with the handler (leave out handler=off)")
    if shield is not None and bool(shield) != getattr(cfg, "handler_shield", False):
        if shield and not getattr(cfg, "handler", False):
            raise ValueError("shield=on needs the handler in the world (handler=on)")
        cfg = dataclasses.replace(cfg, handler_shield=bool(shield))
    if mazes:
        world, num_envs = mazes[0], len(mazes)
    else:
        world = resolve_layout(layout or cfg.layout)
    seed = default_seed(cfg) if seed is None else int(seed)
    env = build_env(cfg, algorithm, world, num_envs, seed, curriculum=False, mazes=mazes)
    try:
        parts = algorithm.build(cfg, env)
        state = load_checkpoint(checkpoint_path(folder.path, checkpoint), modules=parts.modules,
                                expect={"algorithm": cfg.algorithm})
    except BaseException:
        env.close()
        raise
    return LoadedRun(cfg, algorithm, world, env, parts, state, seed)


def evaluate_run(run_dir: str | Path, checkpoint: str = "last", episodes: int = 100, layout: str | None = None,
                 seed: int | None = None, num_envs: int = 25, body: str | None = None,
                 handler: bool | None = None, shield: bool | None = None) -> dict:
    """``episodes`` greedy episodes from the fixed start of a run's restored policy (see :func:`load_run`);
    the result is also written to ``<run_dir>/eval/<layout>_<checkpoint>_s<seed>.json`` (``<layout>_fast_...``
    when the fast body walked, ``..._handler_...`` when the handler walked too, ``..._shield_...`` with the shield)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    run = load_run(run_dir, checkpoint, layout, seed, min(episodes, num_envs), body, handler, shield=shield)
    try:
        result = evaluate(run.env, run.parts.greedy, episodes, run.layout.shortest_path_length())
    finally:
        run.env.close()
    result = {"run_dir": str(run_dir), "algorithm": run.cfg.algorithm, "trained_on": run.cfg.layout,
              "layout": run.layout.name, "body": run.cfg.body, "handler": getattr(run.cfg, "handler", False),
              "shield": getattr(run.cfg, "handler_shield", False), "checkpoint": checkpoint,
              "frames": run.state["counters"]["frames"], "seed": run.seed, **result}
    result["json"] = str(write_evaluation(evaluation_json(run_dir, run.cfg, run.layout.name, checkpoint, run.seed),
                                          result))
    return result


def evaluate_set(run_dir: str | Path, name: str, checkpoint: str = "last", mazes_count: int | None = None,
                 seed: int | None = None, body: str | None = None, handler: bool | None = None,
                 num_envs: int = 25, shield: bool | None = None) -> dict:
    """One greedy episode on each maze of the held-out set ``name`` (``heldout_static``, ``heldout_dynamic``),
    from its own start to its own goal: the generalisation measure (issue 15). Maze k runs with the env seed
    ``seed + k`` (default: the run's seed + 20000 + k). The mazes play ``num_envs`` at a time, as the sub-envs of
    one batched world (:func:`load_run`'s ``mazes``): maze k's episode is the one a world of maze k alone, seeded
    ``seed + k``, plays (tested), in a fraction of the time. Writes
    ``<run_dir>/eval/<name>[_fast]_<ckpt>_s<seed>.json`` with the summary and one row per maze."""
    from guidedog.envs import mazes

    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    layouts = mazes.heldout(name)[:mazes_count]
    first_seed = default_seed(evaluated_config(run_dir, body)[1]) if seed is None else int(seed)
    results = []
    for start in range(0, len(layouts), num_envs):
        chunk = layouts[start:start + num_envs]
        run = load_run(run_dir, checkpoint, seed=first_seed + start, body=body, handler=handler, mazes=chunk,
                       shield=shield)
        try:
            results += evaluate_episodes(run.env, run.parts.greedy, len(chunk))
        finally:
            run.env.close()
    cfg, frames = run.cfg, run.state["counters"]["frames"]
    rows = [{"layout": maze.name, **episode} for maze, episode in zip(layouts, results, strict=True)]
    result = {"run_dir": str(run_dir), "algorithm": cfg.algorithm, "trained_on": cfg.layout, "layout": name,
              "body": cfg.body, "handler": getattr(cfg, "handler", False),
              "shield": getattr(cfg, "handler_shield", False), "checkpoint": checkpoint, "frames": frames,
              "seed": first_seed, **summarise(results, float("nan")), "mazes": rows}
    result["json"] = str(write_evaluation(evaluation_json(run_dir, cfg, name, checkpoint, first_seed), result))
    return result


def write_evaluation(out: Path, result: dict) -> Path:
    """Write ``result`` to ``out`` and return ``out``. An evaluation already there with another episode count is
    kept, renamed ``<stem>_e<its episodes>.json``, not overwritten: 300 episodes of a policy must not erase its
    100 (``written_evaluation`` still finds it: the name matches the same pattern). The same count is the same
    measurement, rerun: the newer replaces the older, under either name."""
    out.parent.mkdir(exist_ok=True)
    if out.is_file():
        try:
            earlier = json.loads(out.read_text()).get("episodes")
        except (ValueError, AttributeError):
            earlier = None  # unreadable: keep it under a name of its own all the same
        if earlier != result.get("episodes"):
            out.replace(out.with_name(f"{out.stem}_e{earlier if isinstance(earlier, int) else 'unknown'}.json"))
    out.write_text(json.dumps(to_jsonable(result), indent=2) + "\n")
    return out


def written_evaluation(run_dir: str | Path, layout: str, checkpoint: str, body: str, episodes: int) -> dict | None:
    """What an evaluation of ``checkpoint`` on ``layout`` (a map or a held-out set) with ``episodes`` episodes on
    ``body``, without a handler, already wrote into ``<run_dir>/eval/`` (any env seed), without its per-maze rows;
    None if none did. Lets a benchmark read back what ``guidedog eval`` measured instead of measuring it again.
    An evaluation older than the checkpoint file is not read back: it measured an earlier policy of that name
    (``last.pt`` of a run resumed since)."""
    written = checkpoint_path(run_dir, checkpoint)
    since = written.stat().st_mtime if written.is_file() else 0.0  # no checkpoint left: nothing newer
    for path in sorted((Path(run_dir) / "eval").glob(f"{layout}{_file_tag(body, False)}_{checkpoint}_s*.json")):
        if path.stat().st_mtime < since:
            continue
        result = json.loads(path.read_text())
        if (result.get("layout"), result.get("body"), result.get("episodes"), result.get("handler")) == (
                layout, body, episodes, False):
            return {k: v for k, v in result.items() if k != "mazes"}
    return None


def default_seed(cfg) -> int:
    """The env seed an evaluation of ``cfg``'s run uses unless told: streams no training or periodic evaluation
    used."""
    return cfg.seed + 2 * EVAL_SEED_OFFSET


def evaluation_json(run_dir: str | Path, cfg, layout_name: str, checkpoint: str, seed: int) -> Path:
    """Where an evaluation of ``checkpoint`` on ``layout_name`` with env seed ``seed`` is written:
    ``<run_dir>/eval/<layout>[_fast][_handler][_shield]_<checkpoint>_s<seed>.json``, the tags naming what ``cfg``
    (as :func:`evaluated_config` gives it) put in the world beyond the layout."""
    tag = _file_tag(cfg.body, getattr(cfg, "handler", False), getattr(cfg, "handler_shield", False))
    return Path(run_dir) / "eval" / f"{layout_name}{tag}_{checkpoint}_s{seed}.json"


def _file_tag(body: str, handler: bool, shield: bool = False) -> str:
    """What an evaluation file's name says beyond the layout: ``_fast`` (not the quadruped), ``_handler``,
    ``_shield``."""
    return ("" if body == "quadruped" else f"_{body}") + ("_handler" if handler else "") + ("_shield" if shield else "")
