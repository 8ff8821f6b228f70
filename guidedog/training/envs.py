"""The envs of a run: the training env (curriculum starts, training time limit) and the evaluation env."""

from __future__ import annotations

import dataclasses
import functools
import itertools
from collections.abc import Sequence

from torchrl.envs import Compose, TransformedEnv

from guidedog.algorithms.common import curriculum_probability
from guidedog.envs import Layout, make_env, mazes

EVAL_SEED_OFFSET = 10_000  # evaluation pedestrians never share streams with training envs
CURRICULUM_CELLS = {"route": "route", "free": "band"}  # "band" with the default band: every reachable free cell


def world_options(cfg, curriculum: bool, training: bool = False) -> dict:
    """``make_env`` options of a run's env: curriculum starts (training only, at the schedule's frame-0
    probability, on the cells ``curriculum_cells`` names), ``train_time_limit`` for training episodes
    (evaluation episodes always get the full ``time_limit``), random goals (``goal=random``, training only:
    evaluation keeps the layout's goal), ``end_on`` (training only: episodes end at those events), how
    pedestrians give way, which body walks (``body`` in training, ``eval_body`` in evaluations), the arcs, the handler
    (when on) and, with ``train_mazes``, the generated mazes training walks (a different one per sub-env)."""
    if cfg.curriculum_cells not in CURRICULUM_CELLS:
        raise ValueError(f"curriculum_cells must be 'route' or 'free', got {cfg.curriculum_cells!r}")
    reset = {}
    if curriculum:
        reset.update(mode=CURRICULUM_CELLS[cfg.curriculum_cells], probability=curriculum_probability(cfg, 0))
    if training and cfg.goal == "random":
        reset.update(goal="random", min_goal_distance=cfg.min_goal_distance)
    time_limit = cfg.train_time_limit if training and cfg.train_time_limit > 0 else cfg.time_limit
    options = {"time_limit": time_limit, "reset": reset or None, "pedestrian_avoidance": cfg.pedestrian_avoidance,
               "body": cfg.body if training else evaluation_body(cfg)}
    if cfg.arcs:  # likewise: a world without arcs gets exactly the options it always got
        options["arcs"] = True
    if cfg.handler:  # only then: the world without a handler gets exactly the options it always got
        options.update(dataclasses.asdict(cfg.handler_config()))
    if training and cfg.end_on:
        options["end_on"] = tuple(cfg.end_on)
    if training and cfg.train_mazes:
        options.update(layouts=list(training_mazes(cfg.seed, cfg.train_mazes, cfg.maze_pedestrians)),
                       layout_every=cfg.layout_every)
    return options


def evaluation_body(cfg) -> str:
    """The body an evaluation env walks: ``eval_body``, or the training body when it says ``same``."""
    return cfg.body if cfg.eval_body == "same" else cfg.eval_body


@functools.lru_cache(maxsize=4)
def training_mazes(seed: int, count: int, pedestrians: int) -> tuple:
    """The first ``count`` mazes of training stream ``seed`` (a list, so a resumed run restores them exactly)."""
    return tuple(itertools.islice(mazes.stream(seed=seed, pedestrians=pedestrians), count))


def build_env(cfg, algorithm, layout: Layout, num_envs: int, seed: int, curriculum: bool,
              training: bool = False, mazes: Sequence[Layout] | None = None) -> TransformedEnv:
    """The batched env with the algorithm's transforms (see :func:`world_options`). ``mazes`` (one per sub-env,
    ``num_envs`` of them): sub-env i walks ``mazes[i]`` (its walls, pedestrians, start and goal) from
    ``RandomState(seed + i)``, exactly as a world of that maze alone seeded ``seed + i`` would; the held-out
    sets are evaluated so, many mazes at once."""
    options = world_options(cfg, curriculum, training)
    if mazes:
        if len(mazes) != num_envs:
            raise ValueError(f"{len(mazes)} mazes for {num_envs} sub-envs: give one maze per sub-env")
        options.update(layouts=list(mazes))
    base = make_env(layout, num_envs=num_envs, seed=seed, **options)
    if mazes:
        for i, maze in enumerate(mazes):
            base.sim.set_maze(i, maze)
        base.sim.seed(seed)  # fresh streams, as a world of one maze starts with (set_maze draws nothing today)
    return TransformedEnv(base, Compose(*algorithm.transforms(cfg, layout)))


def uses_curriculum(cfg) -> bool:
    return cfg.curriculum_start > 0 or cfg.curriculum_end > 0
