"""Checkpoints: what a run's future depends on, written atomically, read back with errors that name the file.

A checkpoint is one ``torch.save`` dict: ``format``, ``meta`` (algorithm, layout), ``counters`` (frames,
episodes), ``modules`` and ``optimizers`` (state dicts), ``updater`` (replay buffer, target counter, ...) and
``hooks`` (their own state: the best evaluation, the next evaluation's frame, ...), ``rng`` (torch, python,
numpy) and ``world`` (every sub-env's physics, pedestrians and random streams, and the collector's carried
tensordict). docs/reliability.md lists it all and what resume guarantees.
"""

from __future__ import annotations

import os
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path

import torch

FORMAT = "guidedog-checkpoint-2"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: missing, corrupt, from another algorithm / layout, or not finite."""


def _finite(state_dicts: dict) -> bool:
    for sd in state_dicts.values():
        for value in sd.values():
            if torch.is_tensor(value) and value.is_floating_point() and not torch.isfinite(value).all():
                return False
    return True


def save_checkpoint(path: str | Path, state: dict) -> None:
    """Write ``state`` to ``path`` atomically: a crash mid-write never leaves a half-written checkpoint, and
    weights that are not finite are never written; a write that fails (full disk, unwritable folder) is a
    :class:`CheckpointError` and the previous checkpoint stays."""
    path = Path(path)
    if not _finite(state.get("modules", {})):
        raise CheckpointError(f"refusing to write {str(path)!r}: a module holds NaN or infinite values")
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"format": FORMAT, **state}, tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except (OSError, RuntimeError) as e:  # a full disk, an unwritable folder (torch wraps some as RuntimeError)
        tmp.unlink(missing_ok=True)
        raise CheckpointError(f"cannot write checkpoint {str(path)!r} ({e}); the previous one is intact") from None


SNAPSHOT = re.compile(r"frames_\d+")  # a periodic evaluation's policy, kept with snapshots=true


def check_checkpoint_name(name: str) -> str:
    """``last`` (the final policy), ``best`` (the best periodic evaluation) or ``frames_<N>`` (a snapshot)."""
    if name not in ("last", "best") and not SNAPSHOT.fullmatch(name):
        raise ValueError(f"checkpoint must be 'last', 'best' or 'frames_<N>' (a snapshot), got {name!r}")
    return name


def snapshots(run_dir: str | Path) -> list[tuple[int, Path]]:
    """A run folder's kept snapshots (``checkpoints/frames_<N>.pt``, ``snapshots=true``) as ``(N, path)``, oldest
    first; empty when it kept none."""
    return sorted((int(p.stem.removeprefix("frames_")), p) for p in (Path(run_dir) / "checkpoints").glob("frames_*.pt")
                  if SNAPSHOT.fullmatch(p.stem))


def checkpoint_path(path: str | Path, name: str = "last") -> Path:
    """A run folder's ``checkpoints/<name>.pt``, or ``path`` itself when it is a file."""
    path = Path(path)
    return path / "checkpoints" / f"{name}.pt" if path.is_dir() else path


def load_checkpoint(path: str | Path, *, modules: dict | None = None, optimizers: dict | None = None,
                    expect: dict | None = None) -> dict:
    """Read a checkpoint (a file, or a run folder's ``checkpoints/last.pt``), check that its ``meta`` matches
    ``expect`` (so a DQN checkpoint is never loaded into a PPO run), restore ``modules`` and ``optimizers`` in
    place if given, and return the whole state. Every problem raises :class:`CheckpointError` naming the file."""
    path = checkpoint_path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {str(path)!r}")
    try:
        # torch.load does not check the archive's CRCs: a flipped bit in a tensor would load as a wrong number
        with zipfile.ZipFile(path) as archive:
            damaged = archive.testzip()
        if damaged is not None:
            raise ValueError(f"{damaged} fails its CRC check")
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - zipfile and torch raise many types for a damaged file
        reason = " ".join(str(e).split())[:300] or type(e).__name__
        raise CheckpointError(f"checkpoint {str(path)!r} is corrupt or not a checkpoint: {reason}") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{str(path)!r} is not a guidedog checkpoint (format {FORMAT})")
    problem = _structure_problem(state)
    if problem:
        raise CheckpointError(f"checkpoint {str(path)!r} is damaged: {problem}")
    for key, value in (expect or {}).items():
        if state["meta"].get(key) != value:
            raise CheckpointError(
                f"checkpoint {str(path)!r} was written for {key}={state['meta'].get(key)!r}, not {value!r}"
            )
    if modules or optimizers:
        restore_state(state, modules or {}, optimizers or {}, path)
    return state


def _structure_problem(state: dict) -> str | None:
    """What is wrong with a loaded checkpoint's layout (as :meth:`Trainer.state_dict` writes it), or None."""
    for key in ("meta", "counters", "modules", "optimizers", "updater", "hooks", "rng"):
        if not isinstance(state.get(key), Mapping):
            return f"{key!r} is {type(state.get(key)).__name__}, not a dict"
    if "world" in state and state["world"] is not None and not isinstance(state["world"], Mapping):
        return f"'world' is {type(state['world']).__name__}, not a dict"
    for key in ("frames", "episodes"):
        value = state["counters"].get(key)
        if type(value) is not int or value < 0:
            return f"counter {key!r} is {value!r}, not a count"
    for group in ("modules", "optimizers"):
        for name, sd in state[group].items():
            if not isinstance(sd, Mapping):
                return f"{group[:-1]} {name!r} holds a {type(sd).__name__}, not a state dict"
    if not _finite(state["modules"]):
        return "a module holds NaN or infinite values"
    return None


def restore_state(state: dict, modules: dict, optimizers: dict, path: str | Path = "checkpoint") -> None:
    """Load the state dicts of ``state`` into ``modules`` and ``optimizers`` (in place)."""
    missing = set(modules) - set(state["modules"])
    if missing:
        raise CheckpointError(f"checkpoint {str(path)!r} lacks modules {sorted(missing)}")
    try:
        for key, module in modules.items():
            module.load_state_dict(state["modules"][key])
        for key, opt in optimizers.items():
            if opt is not None and key in state["optimizers"]:
                opt.load_state_dict(state["optimizers"][key])
    except (RuntimeError, ValueError, KeyError, TypeError, AttributeError, IndexError) as e:
        reason = " ".join(str(e).split())[:300]
        raise CheckpointError(f"checkpoint {str(path)!r} does not fit this model (sizes changed?): {reason}") from None


