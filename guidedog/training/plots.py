"""Training plots of one run from its episode records (the thesis's per-run figures), read by
:func:`guidedog.logging.read_columns`."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from guidedog.logging.records import read_columns


def trailing_windows(values: np.ndarray, window: int) -> np.ndarray:
    """[N, window] trailing windows (NaN-padded at the start), a view: no Python loop over episodes."""
    values = np.asarray(values, dtype=float)
    padded = np.concatenate([np.full(window - 1, np.nan), values])
    return np.lib.stride_tricks.sliding_window_view(padded, window)


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average (NaN-aware) over ``window`` episodes; all-NaN windows give NaN."""
    values = np.asarray(values, dtype=float)
    if len(values) == 0:
        return values
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(trailing_windows(values, window), axis=1)


def plot_training(records_path: str | Path, out_dir: str | Path, window: int = 50) -> list[Path]:
    """Reward, steps (goal-reached marked), success and collision-free success rates, and collisions per episode;
    PNG files written."""
    rec = read_columns(records_path)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if len(rec.get("episode", [])) == 0:
        return []
    ep = rec["episode"]
    window = max(1, min(window, len(ep) // 5 or 1))
    success = rec["reached_goal"] > 0.5
    figures = {
        "reward": ("return per episode", rec["return"], None),
        "steps": ("steps per episode (stars: goal reached)", rec["steps"], success),
        "success": (f"success rate (moving {window} episodes; dashed: collision-free)", success.astype(float), None),
        "collisions": ("collisions per episode", rec["collisions"], None),
    }
    written = []
    for name, (title, values, marks) in figures.items():
        fig = Figure(figsize=(6, 3.2))  # no pyplot: no global backend switch, no figure manager to close
        ax = fig.subplots()
        if name != "success":
            ax.plot(ep, values, color="tab:blue", alpha=0.25, lw=0.8, label="raw")
        ax.plot(ep, smooth(values, window), color="tab:blue", lw=1.8, label=f"mean of {window}")
        if name == "success":  # a collision is a failure for a guide dog: shown beside every success rate
            free = (success & (rec["collisions"] == 0)).astype(float)
            ax.plot(ep, smooth(free, window), color="tab:red", lw=1.4, ls="--", label="collision-free")
        if marks is not None and marks.any():
            ax.scatter(ep[marks], values[marks], marker="*", color="tab:green", s=18, label="goal reached",
                       zorder=3)
        ax.set_xlabel("episode")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        path = out_dir / f"{name}.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        written.append(path)
    return written
