"""One training run from a config: its folder, envs, the algorithm's parts, the hooks, and resume.

``train("ppo", layout="simple")`` builds a :class:`~guidedog.training.trainer.Trainer` with the default hooks
(curriculum, records, progress, evaluation, your hooks, checkpoint, logger, summary), trains, and returns the
summary. ``resume=<run folder>`` continues the run saved there: its own ``config.json`` (only the budget keys may
change), its last checkpoint, and its records cut back to that checkpoint.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential

from guidedog.algorithms import Algorithm, get_algorithm
from guidedog.algorithms.common import curriculum_probability
from guidedog.config import BUDGET_KEYS, ConfigError, apply_overrides, to_dict
from guidedog.envs import resolve_layout
from guidedog.errors import require_ray
from guidedog.logging import make_logger
from guidedog.training.checkpoint import checkpoint_path, load_checkpoint
from guidedog.training.envs import EVAL_SEED_OFFSET, build_env, uses_curriculum
from guidedog.training.hooks import (
    CheckpointHook,
    CurriculumHook,
    EndOnHook,
    EndOnSwitch,
    EvaluationHook,
    Hook,
    LoggerHook,
    ProgressHook,
    RecordsHook,
    ResetProbability,
    SummaryHook,
    WeightAverageHook,
)
from guidedog.training.run_folder import RunFolder, RunFolderError
from guidedog.training.trainer import Trainer
from guidedog.training.updaters import make_updater

NOT_COMPARED = ("resume", "run_dir")  # where the run lives, not what it computes


def default_run_dir(cfg) -> Path:
    """``runs/<algorithm>_<layout>_s<seed>``; trained on generated mazes ``runs/<algorithm>_mazes<N>_s<seed>``, and
    ``_fast`` after the seed for the fast body, ``_handler`` with the handler, ``_map_free`` for a policy that
    reads no route and no position (``observation_mode=map_free``: recipes/ppo_map_free.py and
    recipes/ppo_generalise.py on their defaults must not want the same folder)."""
    where = f"mazes{cfg.train_mazes}" if getattr(cfg, "train_mazes", 0) else resolve_layout(cfg.layout).name
    body = "_fast" if getattr(cfg, "body", "quadruped") == "fast" else ""
    handler = "_handler" if getattr(cfg, "handler", False) else ""
    mode = "_map_free" if getattr(cfg, "observation_mode", "") == "map_free" else ""
    return Path("runs") / f"{cfg.algorithm}_{where}_s{cfg.seed}{body}{handler}{mode}"


def resolve_config(algorithm: Algorithm, base, overrides: dict):
    """``base`` with ``overrides`` for a new run; for ``resume=FOLDER`` the folder's saved config with only the
    budget keys of ``overrides`` applied (any other override that differs from the saved run is an error)."""
    if overrides.get("algorithm", algorithm.name) != algorithm.name:
        raise ConfigError(f"config key 'algorithm': this run trains {algorithm.name!r}, not "
                          f"{overrides['algorithm']!r} (pick the algorithm by its recipe or `guidedog train ALGO`)")
    saved = None
    if overrides.get("resume"):
        path = Path(str(overrides["resume"]))
        if path.is_file() and path.parent.name == "checkpoints":
            path = path.parent.parent
        saved = RunFolder(path).read_config(algorithm.config_cls) if (path / "config.json").is_file() else None
        if saved is None:
            raise RunFolderError(f"resume={overrides['resume']}: no run there (no config.json)")
    # a resume's overrides go on the saved run, not on the recipe's defaults: a budget the defaults refuse
    # (total_frames under their average_from) may suit the saved run
    cfg = apply_overrides(base if saved is None else saved, overrides)
    if cfg.algorithm != algorithm.name:
        cfg = dataclasses.replace(cfg, algorithm=algorithm.name)
    if getattr(cfg, "collector", "local") == "ray":
        require_ray("collector=ray")  # a one-line error naming the extra, before any run folder is made
    if saved is None:
        return cfg
    for key in overrides:
        if key in BUDGET_KEYS or key in NOT_COMPARED:
            continue
        if getattr(cfg, key) != getattr(saved, key):
            raise ConfigError(f"resume: {key}={getattr(cfg, key)!r} differs from the saved run's "
                              f"{getattr(saved, key)!r}; only {', '.join(BUDGET_KEYS)} may change on resume")
    if overrides.get("run_dir") and Path(cfg.run_dir).resolve() != path.resolve():
        raise ConfigError(f"resume={cfg.resume} with run_dir={cfg.run_dir}: a resumed run stays in its folder")
    budget = {k: getattr(cfg, k) for k in BUDGET_KEYS if k in overrides}
    return dataclasses.replace(saved, **budget, resume=str(path), run_dir=str(path))


def open_folder(cfg) -> RunFolder:
    """The run's folder, locked: the saved one for ``cfg.resume``, else a new one (``config.json`` written)."""
    return RunFolder.open(cfg.resume) if cfg.resume else RunFolder.create(cfg.run_dir or default_run_dir(cfg), cfg)


def make_trainer(cfg, algorithm: Algorithm | None = None, hooks: Sequence[Hook] = ()) -> tuple[Trainer, RunFolder]:
    """The trainer of a run (resumed from its checkpoint when ``cfg.resume``) and its locked folder."""
    algorithm = algorithm or get_algorithm(cfg.algorithm)
    layout = resolve_layout(cfg.layout)
    folder = open_folder(cfg)
    try:
        torch.manual_seed(cfg.seed)
        world = functools.partial(build_env, cfg, algorithm, layout)
        env = world(cfg.num_envs, cfg.seed, uses_curriculum(cfg), training=True)
        parts = algorithm.build(cfg, env)
        return assemble(cfg, algorithm.family, folder, layout, world, env, parts, hooks), folder
    except BaseException:
        folder.unlock()
        raise


def assemble(cfg, family: str, folder: RunFolder, layout, world, env, parts,
             user_hooks: Sequence[Hook] = ()) -> Trainer:
    """The library's trainer for an algorithm's ``parts`` (of ``family``) trained on ``env``, with the standard
    hooks (curriculum, end_on's switch, records, progress, evaluation, ``user_hooks``, checkpoint, logger,
    summary); restored from the folder's checkpoint when ``cfg.resume``. ``world(num_envs, seed, curriculum,
    training=False)`` builds the env with its transforms: the evaluation and media envs, and (picklable) the
    workers' envs when ``cfg.num_workers > 1`` or the Ray actors' envs when ``cfg.collector == "ray"``."""
    if parts.frames_per_batch % cfg.num_envs:
        raise ConfigError(f"frames_per_batch ({parts.frames_per_batch}) must be a multiple of num_envs "
                          f"({cfg.num_envs})")
    if cfg.init_from and not cfg.resume:  # a resumed run restores its own checkpoint instead
        load_checkpoint(cfg.init_from, modules=parts.modules, expect={"algorithm": cfg.algorithm})
    eval_env = world(min(cfg.eval_episodes, 16), cfg.seed + EVAL_SEED_OFFSET, False)
    policy, hooks = parts.policy, []
    if uses_curriculum(cfg):
        reset_probability = ResetProbability(curriculum_probability(cfg, 0))
        policy = TensorDictSequential(reset_probability, parts.policy)
        hooks.append(CurriculumHook(reset_probability, functools.partial(curriculum_probability, cfg)))
    if getattr(cfg, "end_on_from", 0) > 0:  # the config refuses it without end_on
        switch = EndOnSwitch(False)
        policy = TensorDictSequential(switch, policy)
        hooks.append(EndOnHook(switch, cfg.end_on_from))
    route_length = layout.shortest_path_length()
    info = {"algorithm": cfg.algorithm, "layout": layout.name, "seed": cfg.seed}
    media_env = functools.partial(world, 1, cfg.seed + EVAL_SEED_OFFSET, False) if cfg.media else None
    hooks += [
        RecordsHook(folder.path / "episodes.csv", cfg.algorithm, layout.name, cfg.seed, route_length,
                    handler=getattr(cfg, "handler", False)),
        ProgressHook(f"{cfg.algorithm} {layout.name}", enabled=cfg.progress),
        *([WeightAverageHook(parts.modules, cfg.average_from)] if cfg.average_from else []),  # before the final eval
        EvaluationHook(eval_env, parts.greedy, cfg.eval_episodes, cfg.eval_every, route_length,
                       folder.path / "evaluations.csv"),
        *user_hooks,
        CheckpointHook(folder.path / "checkpoints", snapshots=cfg.snapshots),
        LoggerHook(make_logger(cfg.logger, folder.path, exp_name="metrics", config=to_dict(cfg))),
        SummaryHook(folder.path, info, layout, parts.greedy, cfg.time_limit, media_env),
    ]
    optimizer = getattr(parts, "optimizer", None)
    if cfg.num_workers > 1 or cfg.collector == "ray":  # each worker / actor builds its own; this one gave the specs
        env.close()
        env = functools.partial(world, cfg.num_envs, cfg.seed, uses_curriculum(cfg), training=True)
    trainer = Trainer(env, policy, make_updater(family, parts),
                      total_frames=cfg.total_frames, max_episodes=cfg.max_episodes, hooks=hooks,
                      modules=parts.modules, optimizers={"optimizer": optimizer} if optimizer is not None else {},
                      meta={"algorithm": cfg.algorithm, "layout": layout.name}, run_dir=folder.path,
                      num_workers=cfg.num_workers, torch_threads=cfg.torch_threads or None,
                      update_threads=cfg.update_threads or None, seed=cfg.seed,
                      replay_limit_mb=cfg.checkpoint_replay_mb, collector=cfg.collector,
                      num_collectors=cfg.num_collectors)
    if cfg.resume:
        _restore(trainer, folder)
    return trainer


def _restore(trainer: Trainer, folder: RunFolder) -> None:
    """The last checkpoint (if one was written), then records cut back to it."""
    path = checkpoint_path(folder.path)
    if path.is_file():
        state = load_checkpoint(path, expect=trainer.meta)
        trainer.load_state_dict(state, path)
    moved = folder.cut_back(trainer.episodes, trainer.frames)
    aside = ", ".join(f"{n} rows of {name}" for name, n in moved.items() if n)
    print(f"resumed {folder.path} at {trainer.frames} frames, {trainer.episodes} episodes"
          + (f" ({aside} written after that checkpoint moved to *.after_checkpoint.csv)" if aside else ""))


def train(algorithm: str | Algorithm, config=None, *, hooks: Sequence[Hook] = (), **overrides) -> dict:
    """Train a registered algorithm (a name or an :class:`~guidedog.algorithms.Algorithm`) and return the run
    summary. ``config`` defaults to the algorithm's default config; ``overrides`` are applied on top; ``hooks``
    join the default ones (after evaluation, before checkpoint and logger)."""
    algo = get_algorithm(algorithm) if isinstance(algorithm, str) else algorithm
    if config is not None:  # a whole config: every key that differs from the defaults counts as chosen
        defaults = algo.default_config()
        chosen = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)
                  if getattr(config, f.name) != getattr(defaults, f.name)}
        overrides = {**chosen, **overrides}
    return run_config(algo, algo.default_config(), overrides, hooks)


def run_config(algo: Algorithm, base, overrides: dict, hooks: Sequence[Hook] = ()) -> dict:
    """Resolve ``base`` + ``overrides`` (resume included), train, release the folder; the summary."""
    cfg = resolve_config(algo, base, overrides)
    trainer, folder = make_trainer(cfg, algo, hooks)
    try:
        trainer.fit()
    finally:
        folder.unlock()
    return trainer.hook_named("summary").summary
