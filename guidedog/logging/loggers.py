"""Logger factory: TorchRL's CSV / TensorBoard / wandb loggers, all writing under the run folder.

The backends are TorchRL's own (:class:`CSVLogger`, :class:`TensorboardLogger`, :class:`WandbLogger`), so
anything written for TorchRL loggers works; this module only picks one by name, puts its files under
``run_dir``, logs the run's config as hyperparameters and keeps wandb offline unless asked otherwise.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import numbers
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger, WandbLogger

from guidedog.logging.jsonable import to_jsonable

__all__ = ["LOGGER_KINDS", "log_metrics", "make_logger"]

LOGGER_KINDS = ("csv", "tensorboard", "wandb")
_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb"}


def make_logger(
    kind: str,
    run_dir: str | os.PathLike[str],
    exp_name: str = "run",
    config: Mapping[str, Any] | Any | None = None,
    *,
    offline: bool = True,
    **kwargs: Any,
) -> Logger:
    """A TorchRL logger of ``kind`` ("csv", "tensorboard" or "wandb") writing under ``run_dir``.

    Where the files go: csv -> ``run_dir/exp_name/scalars/<metric>.csv`` (one ``step,value`` line per call,
    flushed at once; the config in ``texts/hparams0.txt``); tensorboard -> an event file in
    ``run_dir/exp_name/`` (the config as hparams in a timestamped sub-folder); wandb -> ``run_dir/wandb/
    offline-run-*/`` (upload later with ``wandb sync <that folder>``), project "guidedog" unless given.

    ``config`` (a mapping or a dataclass instance) is logged as hyperparameters: flattened to ``a.b`` keys with
    non-scalar values turned into strings where the backend needs flat scalars (csv, tensorboard), nested as
    is for wandb. ``offline`` only affects wandb: True (default) needs no account and no network. TorchRL's
    ``WandbLogger(offline=True)`` sets ``WANDB_MODE=dryrun`` for the whole process; here the run is started
    with ``mode="offline"`` and ``WANDB_MODE`` is put back as it was, so a later online logger is not silently
    offline. ``**kwargs`` go to the TorchRL logger (e.g. ``project``, ``group``, ``id`` for wandb).
    """
    if kind not in LOGGER_KINDS:
        raise ValueError(f"unknown logger kind {kind!r}; valid kinds: {', '.join(LOGGER_KINDS)}")
    package = _PACKAGES.get(kind)
    if package is not None and importlib.util.find_spec(package) is None:
        raise ImportError(
            f"the {kind!r} logger needs the {package!r} package: pip install {package} "
            "(or pip install 'guidedog[loggers]' for every backend)"
        )
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    params = _to_dict(config) if config is not None else None

    if kind == "csv":
        logger = CSVLogger(exp_name, log_dir=str(run_dir), **kwargs)
    elif kind == "tensorboard":
        logger = TensorboardLogger(exp_name, log_dir=str(run_dir), **kwargs)
    else:
        kwargs.setdefault("project", "guidedog")
        if offline:
            kwargs.setdefault("mode", "offline")
        previous = os.environ.get("WANDB_MODE")
        try:
            logger = WandbLogger(exp_name, offline=offline, save_dir=str(run_dir), **kwargs)
        finally:
            if previous is None:
                os.environ.pop("WANDB_MODE", None)
            else:
                os.environ["WANDB_MODE"] = previous
    if params:
        if kind == "wandb":
            logger.log_hparams(to_jsonable(params, default=str))
        else:
            logger.log_hparams(_flat_scalars(params))
    return logger


def log_metrics(logger: Logger, metrics: Mapping[str, Any], step: int | None = None) -> dict[str, float]:
    """Log every finite scalar of a flat ``metrics`` dict at ``step``; return what was logged.

    Skipped on purpose: ``None``, strings and other non-numbers, tensors/arrays with more than one element,
    and NaN / ±inf values (e.g. "success rate of the last 100 episodes" before any episode ended). A skipped
    value leaves a gap in the curve instead of a NaN point that breaks plots and smoothing. Bools log as 0/1.
    One call per step (``logger.log_metrics``) so wandb writes a single history row.
    """
    clean: dict[str, float] = {}
    for name, value in metrics.items():
        number = _scalar(value)
        if number is not None and math.isfinite(number):
            clean[str(name)] = number
    if clean:
        if hasattr(logger, "log_metrics"):
            logger.log_metrics(clean, step=step)
        else:
            for name, number in clean.items():
                logger.log_scalar(name, number, step=step)
    return clean


# ---------------------------------------------------------------------------------------------------- helpers
def _scalar(value: Any) -> float | None:
    """``value`` as a float if it is a single number (Python, numpy or a one-element tensor), else None."""
    if isinstance(value, numbers.Real):  # bool, int, float and numpy's real scalars
        return float(value)
    shape = getattr(value, "shape", None)
    if shape is not None and hasattr(value, "item") and math.prod(shape) == 1:
        item = value.item()
        if isinstance(item, numbers.Real):
            return float(item)
    return None


def _to_dict(config: Any) -> dict[str, Any]:
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return dataclasses.asdict(config)
    if isinstance(config, Mapping):
        return dict(config)
    raise TypeError(f"config must be a mapping or a dataclass instance, got {type(config).__name__}")


def _flat_scalars(params: Mapping[str, Any], prefix: str = "") -> dict[str, bool | int | float | str]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``; values other than bool/int/float/str become strings, since
    TensorBoard's hparams accept only those."""
    out: dict[str, bool | int | float | str] = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            value = dataclasses.asdict(value)
        if isinstance(value, Mapping):
            out.update(_flat_scalars(value, prefix=f"{name}."))
        elif isinstance(value, bool | int | float | str):
            out[name] = value
        else:
            number = _scalar(value)
            out[name] = number if number is not None else str(value)
    return out
