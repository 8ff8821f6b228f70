"""Typed run configs overridden from the command line as ``key=value`` (hydra-style), with clear errors.

A config is a dataclass; every field can be overridden (``python recipes/dqn_dynamic.py total_frames=5000
logger=tensorboard hidden=[256,256]``), ``--help`` lists the fields with their types, defaults and help texts,
an unknown key or a value of the wrong type is a :class:`ConfigError` naming it, and the resolved config is
saved into the run folder as JSON (and can be loaded back with :func:`load_config`).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A bad config key or value; the message names it and what was expected."""


_DEFAULT = object()


def option(default, help: str = "", *, choices: tuple | None = None, minimum: float | None = None,  # noqa: A002
           maximum: float | None = None, legacy=_DEFAULT, **kwargs):
    """A dataclass field with a help text shown by ``--help``; ``choices``, ``minimum`` and ``maximum`` (of a
    value, or of every item in a list) are checked whenever a config is made, so a bad value is a
    :class:`ConfigError` naming the key, before anything runs. ``legacy`` is the value that reproduces what runs
    saved before the key existed did, when that is not ``default``: :func:`load_config` gives it to a saved
    config that lacks the key, so an old run resumes and evaluates as it trained."""
    metadata = {"help": help, "choices": choices, "minimum": minimum, "maximum": maximum}
    if legacy is not _DEFAULT:
        metadata["legacy"] = legacy
    if isinstance(default, list | dict | set):
        return field(default_factory=lambda: type(default)(default), metadata=metadata, **kwargs)
    return field(default=default, metadata=metadata, **kwargs)


def redefault(base: type, name: str, default, help: str | None = None):  # noqa: A002
    """``base``'s field ``name`` with another default (and, given, another help text), its checks kept: a
    subclass's measured default without restating the key."""
    meta = next(f for f in dataclasses.fields(base) if f.name == name).metadata
    return option(default, meta["help"] if help is None else help, choices=meta["choices"],
                  minimum=meta["minimum"], maximum=meta["maximum"], legacy=meta.get("legacy", _DEFAULT))


class Validated:
    """Checks every field's ``choices``, ``minimum`` and ``maximum`` (see :func:`option`) after ``__init__``."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            choices, minimum = f.metadata.get("choices"), f.metadata.get("minimum")
            items = list(value) if isinstance(value, list | tuple) else [value]  # a list key: each of its items
            for item in items if choices is not None else []:
                if item not in choices:
                    close = difflib.get_close_matches(str(item), [str(c) for c in choices], n=1)
                    hint = f"; did you mean {close[0]}?" if close else ""
                    raise ConfigError(f"config key {f.name!r}: expected one of {' | '.join(map(str, choices))}, "
                                      f"got {item!r}{hint}")
            for number in (v for v in items if isinstance(v, int | float) and not isinstance(v, bool)):
                if minimum is not None and not number >= minimum:
                    raise ConfigError(f"config key {f.name!r}: must be >= {minimum}, got {value!r}")
                maximum = f.metadata.get("maximum")
                if maximum is not None and not number <= maximum:
                    raise ConfigError(f"config key {f.name!r}: must be <= {maximum}, got {value!r}")


LOGGER_KINDS = ("csv", "tensorboard", "wandb")
COLLECTOR_KINDS = ("local", "ray")
BUDGET_KEYS = ("total_frames", "max_episodes", "eval_every", "logger", "progress")  # may change on resume


@dataclass
class RunConfig(Validated):
    """Keys every recipe shares."""

    algorithm: str = option("", "registered algorithm name (set by the recipe)")
    layout: str = option("simple", "built-in layout name or path to a text map")
    seed: int = option(0, "seeds the env streams (sub-env i: seed + i) and torch", minimum=0, maximum=2**32 - 1)
    total_frames: int = option(200_000, "macro-steps to train for (all envs together)", minimum=1)
    max_episodes: int = option(0, "also stop after this many training episodes (0: no episode budget)", minimum=0)
    num_envs: int = option(32, "robots stepped together in one batched env", minimum=1)
    num_workers: int = option(1, "collector processes, each stepping num_envs robots (1: in this process)",
                              minimum=1)
    collector: str = option("local", "local: in this process or num_workers processes | ray: TorchRL's RayCollector, "
                                     "num_collectors Ray actors (pip install -e .[ray]; docs/scale.md)",
                            choices=COLLECTOR_KINDS)
    num_collectors: int = option(1, "collector=ray: Ray actors, each stepping num_envs robots (batches stack them)",
                                 minimum=1)
    logger: str = option("csv", "csv | tensorboard | wandb (wandb runs offline without an account)",
                         choices=LOGGER_KINDS)
    run_dir: str = option("", "run folder; default runs/<algorithm>_<layout>_s<seed>")
    init_from: str = option("", "a run folder (its checkpoints/last.pt) or checkpoint file whose weights start this "
                                "new run, e.g. to fine-tune on the quadruped what the fast body learnt (the "
                                "optimizer, counters and schedules start fresh)")
    resume: str = option("", "a run folder to continue: its saved config is used; only "
                             f"{', '.join(BUDGET_KEYS)} may change")
    eval_every: int = option(50_000, "frames between greedy evaluations from the fixed start (0: only at the end)",
                             minimum=0)
    eval_episodes: int = option(10, "episodes per greedy evaluation", minimum=1)
    snapshots: bool = option(False, "also keep the policy of every periodic evaluation, weights only, as "
                                    "checkpoints/frames_<N>.pt: a learning curve on other mazes (guidedog eval "
                                    "RUN checkpoint=frames_<N>) without peeking during training")
    average_from: int = option(0, "the final policy (last.pt) is the mean of the weights after every update from "
                                  "this many frames on (weight averaging; docs/handler.md); periodic evaluations "
                                  "see the weights as they are (0: the last weights)", minimum=0)
    time_limit: int = option(600, "macro-steps per episode before a timeout (evaluation always uses it)", minimum=1)
    train_time_limit: int = option(0, "macro-steps per training episode before a timeout (0: time_limit); "
                                      "shorter episodes mean more (curriculum) starts for the same frames",
                                   minimum=0)
    progress: bool = option(True, "show a progress bar")
    media: bool = option(True, "write a GIF of one greedy episode and a trajectory picture at the end")
    torch_threads: int = option(1, "torch threads while training (restored afterwards; 0: leave as is)", minimum=0)
    update_threads: int = option(0, "torch threads during each update (the gradient steps, while the env waits), "
                                    "torch_threads the rest of the time; 0: torch_threads throughout", minimum=0)
    checkpoint_replay_mb: int = option(1024, "a replay buffer up to this size (MiB) is saved in last.pt, so a resumed "
                                             "run continues exactly; a larger one starts empty again", minimum=0)

    def __post_init__(self):
        super().__post_init__()
        if self.collector == "ray" and self.num_workers > 1:
            raise ConfigError(f"collector=ray with num_workers={self.num_workers}: each Ray collector steps num_envs "
                              "robots in one actor; ask for more actors with num_collectors")
        if self.average_from > self.total_frames:
            raise ConfigError(f"config key 'average_from' ({self.average_from}) is past total_frames "
                              f"({self.total_frames}): no update would be averaged")
        if self.collector == "local" and self.num_collectors > 1:
            raise ConfigError(f"num_collectors={self.num_collectors} needs collector=ray (local collection in "
                              "several processes: num_workers)")


def _strip_optional(tp):
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _split_top_level(text: str) -> list[str]:
    """Split at commas outside brackets, so ``[hidden=[256,256],lr=1e-3]`` keeps its inner list whole."""
    parts, depth, current = [], 0, []
    for ch in text:
        depth += ch in "[("
        depth -= ch in "])"
        if ch == "," and depth == 0:
            parts.append("".join(current))
            current = []
        else:
            current.append(ch)
    parts.append("".join(current))
    return parts


def _convert(key: str, raw: str, tp) -> Any:
    tp, optional = _strip_optional(tp)
    text = raw.strip()
    if optional and text.lower() in ("none", "null", ""):
        return None
    origin = typing.get_origin(tp)
    try:
        if tp is bool:
            low = text.lower()
            if low in ("true", "1", "yes", "on"):
                return True
            if low in ("false", "0", "no", "off"):
                return False
            raise ValueError
        if tp is int:
            digits = text.replace("_", "")
            try:
                return int(digits)  # exact, however long (a float would round 2**63 + 1)
            except ValueError:
                pass
            value = float(digits)  # 1e3 is an int too; inf and nan are not
            if not math.isfinite(value) or value != int(value):
                raise ValueError
            return int(value)
        if tp is float:
            value = float(text.replace("_", ""))
            if math.isnan(value):  # nan would slip past every minimum check (inf is a value: no clipping, ...)
                raise ValueError
            return value
        if tp is str:
            return text
        if origin in (list, tuple):
            inner = typing.get_args(tp)[0] if typing.get_args(tp) else str
            body = text[1:-1] if text[:1] in "[(" and text[-1:] in "])" else text
            items = [s for s in (p.strip() for p in _split_top_level(body)) if s]
            values = [_convert(key, s, inner) for s in items]
            return tuple(values) if origin is tuple else values
    except (ValueError, ConfigError):
        pass
    else:
        raise ConfigError(f"config key {key!r}: unsupported type {tp!r}")
    raise ConfigError(f"config key {key!r}: expected {getattr(tp, '__name__', tp)}, got {raw!r}")


def _fields(cls) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def apply_overrides(config, overrides: dict[str, str] | list[str]):
    """A copy of ``config`` with ``key=value`` overrides (strings) applied and type-checked."""
    if isinstance(overrides, list | tuple):
        overrides = parse_overrides(list(overrides))
    fields = _fields(type(config))
    hints = typing.get_type_hints(type(config))
    changes = {}
    for key, raw in overrides.items():
        if key not in fields:
            close = difflib.get_close_matches(key, fields, n=3)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ConfigError(f"unknown config key {key!r}{hint} (see --help for the keys)")
        changes[key] = _convert(key, raw, hints[key]) if isinstance(raw, str) else raw
    return dataclasses.replace(config, **changes)


def parse_overrides(argv: list[str]) -> dict[str, str]:
    """``["key=value", ...]`` -> ``{key: value}`` (``--key=value`` and dashes in keys accepted)."""
    pairs = {}
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep or not key:
            raise ConfigError(f"expected key=value, got {arg!r} (see --help)")
        pairs[key.strip().lstrip("-").replace("-", "_")] = value
    return pairs


def help_text(config) -> str:
    hints = typing.get_type_hints(type(config))
    lines = [f"{type(config).__name__} keys (override as key=value):"]
    for name, f in _fields(type(config)).items():
        tp, _ = _strip_optional(hints[name])
        tname = getattr(tp, "__name__", str(tp))
        lines.append(f"  {name:<22} {tname:<8} = {getattr(config, name)!r:<14} {f.metadata.get('help', '')}")
    return "\n".join(lines)


def parse_cli(config, argv: list[str]):
    """Apply command-line ``key=value`` arguments; ``--help`` prints the keys and exits."""
    if any(a in ("-h", "--help", "help") for a in argv):
        print(help_text(config))
        raise SystemExit(0)
    try:
        return apply_overrides(config, argv)
    except ConfigError as e:
        raise SystemExit(f"error: {e}") from None


def to_dict(config) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}


def config_json(config) -> str:
    """The config as the JSON text a run folder's ``config.json`` holds (what :func:`load_config` reads)."""
    return json.dumps(to_dict(config), indent=2, sort_keys=True) + "\n"


def save_config(config, path: str | Path) -> None:
    Path(path).write_text(config_json(config))


def load_config(cls, path: str | Path):
    """Load a saved config into ``cls``; unknown keys (a config from another algorithm) are an error. A key the
    file lacks (it was saved before the key existed) takes the key's ``legacy`` value where :func:`option`
    declares one (what those runs did), else its default."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"cannot read config {str(path)!r}: {e}") from None
    fields = _fields(cls)
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"config {str(path)!r} has keys {unknown} that {cls.__name__} does not know")
    hints = typing.get_type_hints(cls)
    values = {}
    for k, v in data.items():
        origin = typing.get_origin(_strip_optional(hints[k])[0])
        values[k] = tuple(v) if origin is tuple and isinstance(v, list) else v
    return cls(**{**_legacy_values(cls), **values})


def _legacy_values(cls) -> dict:
    """The keys of ``cls`` that declare a ``legacy`` value (:func:`option`), with it."""
    return {k: f.metadata["legacy"] for k, f in _fields(cls).items() if "legacy" in f.metadata}


def unrecorded_values(cls) -> dict:
    """What each key of ``cls`` loads as from a saved config that lacks it (:func:`load_config`): its ``legacy``
    value where declared, else its default."""
    return to_dict(dataclasses.replace(cls(), **_legacy_values(cls)))
