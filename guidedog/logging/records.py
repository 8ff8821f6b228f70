"""Per-episode records: one CSV row per finished episode, appended and flushed as episodes end.

Why a CSV of episodes besides the logger: the thesis's figures and statistics (reward / steps / collisions per
episode, success, SPL, per-seed aggregation) are computed from individual episodes of many runs, and a plain
CSV is readable by anything, survives a killed process (each row is flushed) and resumes by appending.

The episode values come from :class:`guidedog.envs.EpisodeStatistics`: at a step where ("next", "done") is
True, ("next", "episode", name) holds the finished episode's totals.

One writer (:class:`EpisodeRecorder`) and one reader (:func:`read_columns`, one array per column, what plots and
statistics use; :func:`read_records`, the same read as typed row dicts); the columns and their types are
defined once, in :data:`COLUMNS` and :data:`COLUMN_TYPES`.
"""

from __future__ import annotations

import csv
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

__all__ = ["COLUMNS", "COLUMN_TYPES", "FLOAT_COLUMNS", "HANDLER_COLUMNS", "INT_COLUMNS", "STR_COLUMNS",
           "EpisodeRecorder", "RecordsError", "as_columns", "read_columns", "read_records", "shortest_route", "spl",
           "team_success"]

STATS = ("return", "steps", "collisions", "fell", "reached_goal", "timed_out", "diverged", "path_length",
         "min_clearance", "start_distance")
COLUMNS = (
    "algorithm", "layout", "seed", "episode", "frames",
    "return", "steps", "collisions", "fell", "reached_goal", "timed_out", "diverged", "path_length", "spl",
    "min_clearance", "start_distance", "epsilon", "lr", "entropy",
)  # fmt: skip
#: The handler's statistics (EpisodeStatistics(handler=True)) and the columns they give, written after
#: :data:`COLUMNS` by a recorder of a world with the handler only (so every other run's file keeps its header):
#: smoothness is the handler's absolute heading change per metre walked (rad/m), team success 0/1.
HANDLER_STATS = ("handler_collisions", "near_misses", "handler_min_clearance", "handler_path_length",
                 "handler_turning", "peak_tension", "team_arrived")
HANDLER_COLUMNS = ("handler_collisions", "near_misses", "handler_min_clearance", "handler_path_length",
                   "handler_smoothness", "peak_tension", "team_success")
#: The one definition of the columns' types, used by the writer and by every reader of episodes.csv.
STR_COLUMNS = ("algorithm", "layout")
INT_COLUMNS = ("seed", "episode", "frames", "steps", "collisions", "fell", "reached_goal", "timed_out", "diverged",
               "handler_collisions", "near_misses", "team_success")
FLOAT_COLUMNS = tuple(name for name in COLUMNS + HANDLER_COLUMNS if name not in STR_COLUMNS and name not in INT_COLUMNS)
COLUMN_TYPES: dict[str, type] = {
    **dict.fromkeys(STR_COLUMNS, str), **dict.fromkeys(INT_COLUMNS, int), **dict.fromkeys(FLOAT_COLUMNS, float),
}


class RecordsError(ValueError):
    """An episode-records file that cannot be appended to or read safely (written with other columns; a cell that
    is not a number in a number column)."""


def shortest_route(start_distance, route_length: float):
    """The route SPL divides by: the episode's own start distance when known (curriculum starts), else the fixed
    start's A* route. Element-wise for arrays, a 0-d array for scalars."""
    start = np.asarray(start_distance, dtype=float)
    return np.where(np.isfinite(start) & (start > 0), start, route_length)


def spl(reached_goal: float, path_length: float, route_length: float) -> float:
    """Success weighted by path length (Anderson et al. 2018): ``S * l / max(l, p)`` for one episode.

    ``l`` is the shortest (A*) route length, ``p`` the path the robot walked; NaN if either is unknown or
    ``l`` is not positive, so a missing measurement never reads as a failure.
    """
    values = (float(reached_goal), float(path_length), float(route_length))
    if not all(math.isfinite(v) for v in values) or values[2] <= 0:
        return math.nan
    success, path, route = values
    return (1.0 if success > 0.5 else 0.0) * route / max(route, path)


def team_success(reached_goal, team_arrived, handler_collisions):
    """Team success (issue 16): the dog reached the goal, the handler was near it at that moment, and the
    handler never collided. Element-wise, bool."""
    return ((np.asarray(reached_goal, float) > 0.5) & (np.asarray(team_arrived, float) > 0.5)
            & (np.asarray(handler_collisions, float) == 0))


class EpisodeRecorder:
    """Appends one row per finished episode to a CSV file at ``path`` (columns :data:`COLUMNS`).

    ``algorithm``, ``layout`` and ``seed`` are written into every row so files of many runs can be
    concatenated; ``route_length`` is the layout's A* route in metres (``Layout.shortest_path_length()``),
    used for SPL when an episode's own start distance ("start_distance") is unknown. Episodes are numbered
    from 1. Opening an existing file appends to it and continues the
    numbering after its last row; its header must be :data:`COLUMNS` (else :class:`RecordsError`, so a file of
    another version is never mixed with new rows). Rows are flushed to the OS after every write (not
    ``fsync``-ed: a killed process loses nothing, a power cut might). ``handler=True`` (a world with the handler)
    adds the :data:`HANDLER_COLUMNS`, from EpisodeStatistics(handler=True)'s statistics.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        algorithm: str,
        layout: str,
        seed: int | None,
        route_length: float | None,
        *,
        episode_key: str = "episode",
        handler: bool = False,
    ):
        self.path = Path(path)
        self.handler = bool(handler)
        self.columns = COLUMNS + (HANDLER_COLUMNS if self.handler else ())
        self.stats = STATS + (HANDLER_STATS if self.handler else ())
        self.algorithm = str(algorithm)
        self.layout = str(layout)
        self.seed = seed
        self.route_length = math.nan if route_length is None else float(route_length)
        self.episode_key = episode_key
        self.path.parent.mkdir(parents=True, exist_ok=True)
        last_episode, needs_header, needs_newline = self._inspect_existing()
        self.episodes = last_episode  # number of the last episode written
        self._file = open(self.path, "a", newline="", encoding="utf-8")  # open for the recorder's lifetime
        self._writer = csv.writer(self._file)
        if needs_newline:  # a row cut short by a killed process: start the next one on its own line
            self._file.write("\n")
        if needs_header:
            self._writer.writerow(self.columns)
        self._file.flush()

    # ------------------------------------------------------------------ writing
    def add_batch(
        self,
        td: TensorDictBase,
        frames: int,
        epsilon: float | None = None,
        lr: float | None = None,
        entropy: float | None = None,
    ) -> list[dict[str, Any]]:
        """Write every episode that finished in ``td`` (a collector batch of any shape) and return the rows.

        An episode finished where ("next", "done") is True (and, if present, ("collector", "mask") marks the
        frame valid). Rows are in time order: for a batch ``[..., T]`` (TorchRL puts time last, or names it
        "time") episodes ending at earlier steps come first, ties in sub-env order. ``frames`` (the total frames
        collected so far), ``epsilon``, ``lr`` and ``entropy`` are copied into each row; NaN when not given.
        """
        done = td.get(("next", "done"), None)
        if done is None:
            raise KeyError("the batch has no ('next', 'done') entry: is it a collector batch?")
        shape = tuple(td.batch_size)
        done = done.reshape(*shape, -1).any(-1) if done.ndim > len(shape) else done.reshape(shape)
        mask = td.get(("collector", "mask"), None)
        if mask is not None:
            done = done & mask.reshape(done.shape).to(torch.bool)
        if not bool(done.any()):
            return []
        index = done.nonzero()  # [K, ndim], in row-major order
        if index.shape[1] > 1:
            time_dim = self._time_dim(td)
            keys = [index[:, d].numpy() for d in reversed(range(index.shape[1])) if d != time_dim]
            order = np.lexsort([*keys, index[:, time_dim].numpy()])
            index = index[torch.as_tensor(order)]
        where = tuple(index.T)
        found = False
        columns: dict[str, np.ndarray] = {}
        for name in self.stats:
            value = td.get(("next", self.episode_key, name), None)
            if value is None:
                columns[name] = np.full(len(index), np.nan)
                continue
            found = True
            value = value.reshape(*shape, -1)[..., 0] if value.ndim > len(shape) else value.reshape(shape)
            columns[name] = value[where].detach().cpu().numpy()
        if not found:
            raise KeyError(
                f"the batch has no ('next', {self.episode_key!r}, ...) statistics: add "
                "guidedog.envs.EpisodeStatistics() to the env's transforms"
            )
        extras = {"epsilon": _number(epsilon), "lr": _number(lr), "entropy": _number(entropy)}
        rows = [
            self._row({name: _number(columns[name][k]) for name in self.stats}, frames, extras)
            for k in range(len(index))
        ]
        self._write(rows)
        return rows

    def add_episode(
        self,
        stats: Mapping[str, float],
        frames: int,
        epsilon: float | None = None,
        lr: float | None = None,
        entropy: float | None = None,
    ) -> dict[str, Any]:
        """Write one episode from a mapping of the :data:`STATS` names (missing ones are NaN), for loops that do
        not go through a collector (e.g. an evaluation rollout); returns the row."""
        extras = {"epsilon": _number(epsilon), "lr": _number(lr), "entropy": _number(entropy)}
        row = self._row({name: _number(stats.get(name)) for name in self.stats}, frames, extras)
        self._write([row])
        return row

    def _row(self, stats: Mapping[str, float], frames: int, extras: Mapping[str, float]) -> dict[str, Any]:
        self.episodes += 1
        row: dict[str, Any] = {
            "algorithm": self.algorithm,
            "layout": self.layout,
            "seed": math.nan if self.seed is None else int(self.seed),
            "episode": self.episodes,
            "frames": int(frames),
        }
        for name in STATS:
            value = float(stats[name])
            row[name] = _as_int(value) if COLUMN_TYPES[name] is int else value
        route = float(shortest_route(float(stats["start_distance"]), self.route_length))
        row["spl"] = spl(stats["reached_goal"], stats["path_length"], route)
        row.update(extras)
        if self.handler:
            for name in ("handler_collisions", "near_misses", "handler_min_clearance", "handler_path_length",
                         "peak_tension"):
                value = float(stats[name])
                row[name] = _as_int(value) if COLUMN_TYPES[name] is int else value
            path = float(stats["handler_path_length"])
            row["handler_smoothness"] = float(stats["handler_turning"]) / path if path > 0 else math.nan
            row["team_success"] = int(team_success(stats["reached_goal"], stats["team_arrived"],
                                                   stats["handler_collisions"]))
        return {name: row[name] for name in self.columns}

    def _write(self, rows: Sequence[Mapping[str, Any]]) -> None:
        if self._file.closed:
            raise ValueError(f"EpisodeRecorder({self.path}) is closed")
        self._writer.writerows([[_format(row[name]) for name in self.columns] for row in rows])
        self._file.flush()

    # ------------------------------------------------------------------ helpers
    def _inspect_existing(self) -> tuple[int, bool, bool]:
        """(last episode number, whether a header must be written, whether the file lacks a final newline)."""
        if not self.path.exists() or self.path.stat().st_size == 0:
            return 0, True, False
        header, rows, _ = _read_table(self.path)
        if tuple(header or ()) != self.columns:
            raise RecordsError(
                f"{self.path} has the columns {list(header or ())}, not the {list(self.columns)} this version writes; "
                "appending would corrupt it. Use another path (or move the old file away)."
            )
        last = 0
        for fields in reversed(rows):
            try:
                last = int(float(fields[COLUMNS.index("episode")]))
                break
            except ValueError:
                continue
        with open(self.path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            ends_with_newline = f.read(1) in (b"\n", b"\r")
        return last, False, not ends_with_newline

    @staticmethod
    def _time_dim(td: TensorDictBase) -> int:
        try:
            names = list(td.names)
        except (RuntimeError, ValueError):
            names = []
        return names.index("time") if "time" in names else td.batch_dims - 1

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"EpisodeRecorder({str(self.path)!r}, episodes={self.episodes})"


def read_columns(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """An episode-records CSV as one numpy array per column of its header, typed by :data:`COLUMN_TYPES`.

    :data:`STR_COLUMNS` (and columns this version does not know, so older or newer files stay readable) are
    ``str`` arrays; :data:`INT_COLUMNS` and :data:`FLOAT_COLUMNS` are float64 arrays, an empty cell NaN (the int
    columns hold whole numbers; float64 so that a missing count stays NaN instead of becoming 0). Rows with the
    wrong number of fields (a write cut short by a killed process) are skipped with a warning; a cell that is not
    a number in a number column is a :class:`RecordsError`. A file without a header gives empty arrays of
    :data:`COLUMNS`.
    """
    return _columns(Path(path), stacklevel=3)


def read_records(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The rows of an episode-records CSV as dicts, typed like :meth:`EpisodeRecorder.add_batch`'s rows: str
    columns str, int columns int, float columns float, empty cells NaN (the same reader as :func:`read_columns`)."""
    columns = _columns(Path(path), stacklevel=3)
    values = []
    for name, column in columns.items():
        cells = column.tolist()
        if COLUMN_TYPES.get(name) is int:  # whole numbers as int; NaN (empty) and anything else stay floats
            cells = [int(v) if math.isfinite(v) and v == int(v) else v for v in cells]
        values.append(cells)
    names = list(columns)
    return [dict(zip(names, row)) for row in zip(*values)]


def as_columns(rows: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Rows (e.g. :meth:`EpisodeRecorder.add_batch`'s) -> one numpy array per column, typed as
    :func:`read_columns` types them (numbers as float64 so NaN fits; str columns as str arrays)."""
    if not rows:
        return _empty_columns(COLUMNS)
    out = {}
    for name in rows[0]:
        values = [row[name] for row in rows]
        kind = COLUMN_TYPES.get(name)
        if kind is str or (kind is None and any(isinstance(v, str) for v in values)):
            out[name] = np.array(values, dtype=str)
        else:
            out[name] = np.array(values, dtype=np.float64)
    return out


def _read_table(path: Path) -> tuple[list[str] | None, list[list[str]], int]:
    """(header or None for an empty file, the rows with as many fields as the header, number of others)."""
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            return None, [], 0
        rows, bad = [], 0
        for fields in reader:
            if not fields:
                continue
            if len(fields) != len(header):
                bad += 1
                continue
            rows.append(fields)
    return header, rows, bad


def _columns(path: Path, stacklevel: int) -> dict[str, np.ndarray]:
    header, rows, bad = _read_table(path)
    if bad:
        warnings.warn(f"{path}: skipped {bad} malformed row(s)", stacklevel=stacklevel)
    if header is None:
        return _empty_columns(COLUMNS)
    cells = np.array(rows, dtype=str).reshape(len(rows), len(header))
    out: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        column = cells[:, j]
        if COLUMN_TYPES.get(name, str) is str:
            out[name] = column
            continue
        try:
            out[name] = np.where(column == "", "nan", column).astype(np.float64)
        except ValueError:
            raise RecordsError(f"{path}: column {name!r} holds a cell that is not a number") from None
    return out


def _empty_columns(names: Sequence[str]) -> dict[str, np.ndarray]:
    return {name: np.array([], dtype=str if COLUMN_TYPES.get(name, str) is str else np.float64) for name in names}


# ---------------------------------------------------------------------------------------------------- cells
def _number(value: Any) -> float:
    """A float; None -> NaN; float32 values by their shortest float32 text (0.1, not 0.10000000149011612),
    so the rows returned and the rows read back from the file are equal."""
    if value is None:
        return math.nan
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().reshape(-1)[0].numpy() if value.numel() == 1 else value.float().mean()
    if isinstance(value, np.floating) and value.dtype.itemsize < 8:
        return float(str(value))
    return float(value)


def _as_int(value: float) -> int | float:
    return int(round(value)) if math.isfinite(value) else value


def _format(value: Any) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, bool | int | np.integer):
        return str(int(value))
    value = float(value)
    if math.isnan(value):
        return ""
    return repr(value)
