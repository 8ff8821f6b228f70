"""A run folder: created once, locked while a process trains in it, never silently overwritten.

It holds ``config.json`` (written when the run starts, never rewritten), ``episodes.csv``, ``evaluations.csv``,
``metrics/``, ``checkpoints/``, ``plots/``, media and ``summary.json``. On resume, the rows written after the
checkpoint (the crash lost the experience they describe) are moved aside into ``*.after_checkpoint.csv``, so the
records read as one unbroken run and nothing already written is lost.
"""

from __future__ import annotations

import csv
import fcntl
import os
from pathlib import Path

from guidedog.config import ConfigError, config_json, load_config


class RunFolderError(ValueError):
    """A run folder that cannot be used as asked: it already holds a run, holds none, or is locked."""


class RunFolder:
    """``RunFolder(path)``; :meth:`create` for a new run, :meth:`open` to resume one; :meth:`lock` before
    training in it (released by :meth:`unlock` or when the process ends, even by SIGKILL)."""

    LOCK = "run.lock"

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock_file = None

    @property
    def config_path(self) -> Path:
        return self.path / "config.json"

    def holds_run(self) -> bool:
        return self.config_path.exists() or (self.path / "episodes.csv").exists()

    @classmethod
    def create(cls, path: str | Path, config) -> RunFolder:
        folder = cls(path)
        if folder.holds_run():
            raise RunFolderError(
                f"run folder {str(folder.path)!r} already holds a run: pass resume={folder.path} to continue it or "
                f"run_dir=... for a new one (nothing was overwritten)"
            )
        folder.path.mkdir(parents=True, exist_ok=True)
        folder.lock()
        write_atomic(folder.config_path, config_json(config))
        return folder

    @classmethod
    def open(cls, path: str | Path) -> RunFolder:
        folder = cls(path)
        if not folder.config_path.is_file():
            raise RunFolderError(f"resume={path}: no run there (no config.json)")
        folder.lock()
        return folder

    def read_config(self, config_cls):
        try:
            return load_config(config_cls, self.config_path)
        except ConfigError as e:
            raise RunFolderError(str(e)) from None

    # ------------------------------------------------------------------ lock
    def lock(self) -> None:
        """An exclusive ``flock`` on ``run.lock``: a second process training here gets a clear error."""
        if self._lock_file is not None:
            return
        f = open(self.path / self.LOCK, "a+")  # noqa: SIM115 - held open for the run's life
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            owner = f.read().strip() or "?"
            f.close()
            raise RunFolderError(
                f"run folder {str(self.path)!r} is locked: another process (pid {owner}) is training in it"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        self._lock_file = f

    def unlock(self) -> None:
        if self._lock_file is not None:
            fcntl.flock(self._lock_file, fcntl.LOCK_UN)
            self._lock_file.close()
            self._lock_file = None

    def __enter__(self) -> RunFolder:
        self.lock()
        return self

    def __exit__(self, *exc) -> None:
        self.unlock()

    # ------------------------------------------------------------------ resume
    def cut_back(self, episodes: int, frames: int) -> dict[str, int]:
        """Move rows written after a checkpoint (episode > ``episodes`` in episodes.csv, frames > ``frames`` in
        evaluations.csv) into ``<name>.after_checkpoint.csv``; returns how many rows moved per file."""
        moved = {}
        for name, column, limit in (("episodes.csv", "episode", episodes), ("evaluations.csv", "frames", frames)):
            moved[name] = _split_csv(self.path / name, column, limit)
        return moved


def write_atomic(path: str | Path, text: str) -> None:
    """``path`` holds either its old content or all of ``text``, whenever the process dies."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _split_csv(path: Path, column: str, limit: float) -> int:
    if not path.exists():
        return 0
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        rows = list(reader)
    if header is None or column not in header:  # a header torn by a crash: keep the file aside, start afresh
        os.replace(path, path.with_name(path.stem + ".torn.csv"))
        return len(rows)
    i = header.index(column)
    kept = [len(r) == len(header) and _number(r[i]) <= limit for r in rows]
    keep = [r for r, k in zip(rows, kept) if k]
    late = [r for r, k in zip(rows, kept) if not k]
    if not late:
        return 0
    aside = path.with_name(path.stem + ".after_checkpoint.csv")
    new = not aside.exists()
    with aside.open("a", newline="") as f:
        writer = csv.writer(f)
        if new:
            writer.writerow(header)
        writer.writerows(late)
        f.flush()
        os.fsync(f.fileno())
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(keep)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return len(late)


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return float("inf")  # a torn row (the process died mid-write) goes aside too
