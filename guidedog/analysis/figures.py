"""The thesis's figures for a whole study, aggregated across seeds (PNG and SVG in ``<out>/figures/``).

Why across seeds: one run's curve mixes the algorithm with its luck. Each curve is the mean over seeds of each
run's moving average, with a 95% t-band across seeds (no band with one seed) and every run's raw values faint
behind it. Time series are drawn twice, against episodes (as the thesis) and against frames (the ``frames``
column: equal compute, which is the fair axis when episode lengths differ). On the episode axis the curves stop
at the shortest run so every point averages all seeds; on the frame axis each run is interpolated onto a common
grid. Raw layers are rasterised so the SVGs stay small.

| file                                  | thesis | what                                                        |
|---------------------------------------|--------|-------------------------------------------------------------|
| ``fig4_reward_{episodes,frames}``     | Fig. 4 | reward per episode, raw and smoothed                        |
| ``fig5_schedules_{episodes,frames}``  | Fig. 5 | epsilon, learning rate (alpha for Q) and PPO's entropy      |
| ``fig6_steps_{episodes,frames}``      | Fig. 6 | steps per episode, goal-reached episodes marked             |
| ``fig7_goal_{episodes,frames}``       | Fig. 7 | mean and median steps to the goal, success rate             |
| ``fig8_collisions_{episodes,frames}`` | Fig. 8 | collisions per episode, smoothed                            |
| ``fig9_reward_box`` / ``fig10_steps_box`` | Figs. 9-10 | per-layout box plots, seed-level test results annotated |
| ``fig11_team``                        | (new)  | with the handler: success, collision-free and team success |
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from scipy import stats

from guidedog.analysis.statistics import analyse, episode_samples
from guidedog.training.plots import smooth, trailing_windows

X_AXES = ("episodes", "frames")
GRID_POINTS = 300


trailing_mean = smooth  # the NaN-aware trailing moving average of the per-run plots, vectorised


def rolling_median(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving median (NaN-aware), the companion of :func:`trailing_mean`."""
    if len(values) == 0:
        return np.asarray(values, dtype=float)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(trailing_windows(values, window), axis=1)


def band(matrix: np.ndarray, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds (rows) and its t-interval per column (``scipy.stats.t.interval``, as
    :func:`guidedog.analysis.statistics.describe`); NaN-aware, no interval below 2 seeds, zero width where every
    seed has the same value."""
    matrix = np.atleast_2d(np.asarray(matrix, dtype=float))
    n = np.isfinite(matrix).sum(axis=0)
    with warnings.catch_warnings():  # all-NaN columns and single seeds: NaN mean / SD, handled below
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(matrix, axis=0)
        sem = np.nanstd(matrix, axis=0, ddof=1) / np.sqrt(np.maximum(n, 1))
    low, high = np.full(mean.shape, np.nan), np.full(mean.shape, np.nan)
    spread = (n >= 2) & (sem > 0)
    low[spread], high[spread] = stats.t.interval(confidence, n[spread] - 1, loc=mean[spread], scale=sem[spread])
    flat = (n >= 2) & (sem == 0)
    low[flat] = high[flat] = mean[flat]
    return mean, low, high


class _Curves:
    """Per (layout, algorithm): the finished runs' columns, with cached smoothing."""

    def __init__(self, runs: Sequence[Mapping[str, Any]], window: int):
        self.groups: dict[tuple[str, str], list[Mapping[str, np.ndarray]]] = {}
        for r in runs:
            rec = r.get("records") or {}
            if r["status"] == "finished" and len(rec.get("episode", [])):
                self.groups.setdefault((r["layout"], r["algorithm"]), []).append(rec)
        shortest = min((len(rec["episode"]) for recs in self.groups.values() for rec in recs), default=1)
        self.window = max(1, min(window, shortest // 5 or 1))
        self._cache: dict[tuple[int, str], np.ndarray] = {}

    def column(self, rec: Mapping[str, np.ndarray], name: str) -> np.ndarray:
        if name == "steps_to_goal":
            return np.where(rec["reached_goal"] > 0.5, rec["steps"], np.nan)
        if name == "success":
            return (rec["reached_goal"] > 0.5).astype(float)
        return np.asarray(rec.get(name, np.full(len(rec["episode"]), np.nan)), dtype=float)

    def smoothed(self, rec, name: str, how: str = "mean") -> np.ndarray:
        key = (id(rec), f"{name}:{how}")
        if key not in self._cache:
            values = self.column(rec, name)
            if how == "raw":
                self._cache[key] = values
            elif how == "median":
                self._cache[key] = rolling_median(values, self.window)
            else:
                self._cache[key] = trailing_mean(values, self.window)
        return self._cache[key]

    def aligned(self, recs, name: str, x: str, how: str = "mean"):
        """(x grid, [seeds, points] smoothed values) for one group on the episode or frame axis."""
        curves = [self.smoothed(rec, name, how) for rec in recs]
        if x == "episodes":
            length = min(len(c) for c in curves)
            return np.arange(1, length + 1), np.stack([c[:length] for c in curves])
        starts = [rec["frames"][0] for rec in recs]
        ends = [rec["frames"][-1] for rec in recs]
        lo, hi = max(starts), min(ends)
        if hi <= lo:
            lo, hi = min(starts), max(ends)
        grid = np.linspace(lo, hi, GRID_POINTS)
        rows = []
        for rec, c in zip(recs, curves):
            finite = np.isfinite(c)
            if finite.sum() < 1:
                rows.append(np.full(len(grid), np.nan))
                continue
            row = np.interp(grid, rec["frames"][finite], c[finite])
            row[(grid < rec["frames"][0]) | (grid > rec["frames"][-1])] = np.nan
            rows.append(row)
        return grid, np.stack(rows)


def _colors(algorithms: Sequence[str]) -> dict[str, Any]:
    cmap = matplotlib.colormaps["tab10"]
    return {a: cmap(i % 10) for i, a in enumerate(algorithms)}


def _xvalues(rec, x: str) -> np.ndarray:
    return rec["episode"] if x == "episodes" else rec["frames"]


def _draw(ax, curves: _Curves, layout: str, algorithms, colors, name: str, x: str, raw: bool = True,
          how: str = "mean", style: str = "-", label: bool = True, marks: Callable | None = None,
          clip: tuple[float, float] | None = None) -> bool:
    """One panel: per algorithm, raw runs faint, optional star marks, the across-seed mean and its 95% band."""
    drew = False
    for algo in algorithms:
        recs = curves.groups.get((layout, algo))
        if not recs:
            continue
        if not any(np.isfinite(curves.column(rec, name)).any() for rec in recs):
            continue
        color = colors[algo]
        if raw:
            for rec in recs:
                ax.plot(_xvalues(rec, x), curves.column(rec, name), color=color, alpha=0.12, lw=0.6,
                        rasterized=True)
        if marks is not None:
            for rec in recs:
                hit = marks(rec)
                if hit.any():
                    ax.scatter(_xvalues(rec, x)[hit], curves.column(rec, name)[hit], marker="*", s=10,
                               color=color, alpha=0.35, lw=0, rasterized=True, zorder=3)
        grid, matrix = curves.aligned(recs, name, x, how)
        mean, lo, hi = band(matrix)
        if clip is not None:
            lo, hi = np.clip(lo, *clip), np.clip(hi, *clip)
        ax.plot(grid, mean, style, color=color, lw=1.8, label=f"{algo} (n={len(recs)})" if label else None)
        if len(recs) > 1:
            ax.fill_between(grid, lo, hi, color=color, alpha=0.2, lw=0)
        drew = True
    return drew


def _finish(fig, axes, path_stem: Path, formats: Sequence[str]) -> dict[str, str]:
    """One legend for the figure (above the panels: matplotlib's "best" placement is slow on long curves)."""
    labels: dict[str, Any] = {}
    for ax in np.ravel(axes):
        ax.grid(alpha=0.3)
        for handle, label in zip(*ax.get_legend_handles_labels()):
            labels.setdefault(label, handle)
    height = fig.get_figheight()
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.2 / height))  # room for the title and the legend above the panels
    if labels:
        fig.legend(list(labels.values()), list(labels), loc="upper center", ncol=min(len(labels), 6), fontsize=8,
                   bbox_to_anchor=(0.5, 1 - 0.22 / height), frameon=False)
    files = {}
    for fmt in formats:
        path = path_stem.with_suffix(f".{fmt}")
        fig.savefig(path, dpi=110, bbox_inches="tight")
        files[fmt] = str(path)
    return files


def _grid(nrows: int, ncols: int, height: float = 3.3):
    """A figure without pyplot: no global backend switch, no figure manager to close, safe beside a notebook."""
    fig = Figure(figsize=(5.4 * ncols, height * nrows))
    return fig, fig.subplots(nrows, ncols, squeeze=False)


def _xlabel(x: str) -> str:
    return "episode" if x == "episodes" else "frames (macro-steps, all envs)"


def _time_series(curves, layouts, algorithms, colors, out: Path, formats, figures: list) -> None:
    w = curves.window
    specs = [
        ("fig4_reward", "Fig. 4: reward per episode", [("return", "return per episode", {})],
         f"Reward per episode: mean over seeds of each run's {w}-episode moving average, 95% band across seeds, "
         "raw episodes faint."),
        ("fig6_steps", "Fig. 6: steps per episode", [("steps", "steps per episode (stars: goal reached)",
                                                     {"marks": lambda rec: rec["reached_goal"] > 0.5})],
         f"Steps per episode ({w}-episode moving average, mean and 95% band across seeds); stars mark the "
         "episodes that reached the goal."),
        ("fig8_collisions", "Fig. 8: collisions per episode", [("collisions", "collisions per episode", {})],
         f"Collisions per episode ({w}-episode moving average, mean and 95% band across seeds)."),
        ("fig5_schedules", "Fig. 5: exploration and learning rates",
         [("epsilon", "epsilon (Q, DQN)", {"raw": False, "how": "raw"}),
          ("lr", "learning rate (alpha for Q; log scale)", {"raw": False, "how": "raw", "logy": True}),
          ("entropy", "policy entropy (PPO)", {"raw": False, "how": "raw"})],
         "Exploration and learning rates over training as logged per episode: epsilon for Q-learning and DQN, "
         "the learning rate (the Q-table step size alpha for Q-learning), PPO's policy entropy."),
        ("fig7_goal", "Fig. 7: steps to the goal and success rate",
         [("steps_to_goal", "steps to the goal (solid: mean, dashed: median)",
           {"raw": False, "clip": (0.0, np.inf)}),
          ("success", "success rate", {"raw": False, "clip": (0.0, 1.0)})],
         f"Steps to the goal over successful episodes in a {w}-episode window (solid: mean, dashed: median; "
         "gaps where no episode of the window reached the goal) and the success rate (moving average), mean and "
         "95% band across seeds."),
    ]
    for stem, title, rows, caption in specs:
        for x in X_AXES:
            fig, axes = _grid(len(rows), len(layouts))
            for j, layout in enumerate(layouts):
                for i, (column, ylabel, options) in enumerate(rows):
                    ax = axes[i, j]
                    kw = {k: v for k, v in options.items() if k != "logy"}
                    drew = _draw(ax, curves, layout, algorithms, colors, column, x, **kw)
                    ys = np.concatenate([np.asarray(ln.get_ydata(), float) for ln in ax.get_lines()] or [[]])
                    if drew and options.get("logy") and (ys[np.isfinite(ys)] > 0).all():
                        ax.set_yscale("log")  # Q's step size (~0.1) and the networks' lr (~1e-4) on one axis
                    if column == "steps_to_goal":
                        _draw(ax, curves, layout, algorithms, colors, column, x, raw=False, how="median",
                              style="--", label=False, clip=(0.0, np.inf))
                    if not drew:
                        ax.text(0.5, 0.5, "not logged / no data", ha="center", va="center", transform=ax.transAxes,
                                color="grey")
                    ax.set_ylabel(ylabel, fontsize=8)
                    ax.set_xlabel(_xlabel(x))
                    if i == 0:
                        ax.set_title(f"{layout}", fontsize=10)
            fig.suptitle(f"{title} (against {x})", fontsize=11, y=1 - 0.02 / fig.get_figheight())
            files = _finish(fig, axes, out / f"{stem}_{x}", formats)
            figures.append({"id": f"{stem}_{x}", "title": f"{title}, against {x}", "caption": caption,
                            "files": files})


def _box_figures(analysis, layouts, algorithms, colors, out: Path, formats, figures: list) -> None:
    runs = analysis["_runs"]
    last = analysis.get("last", 0)
    for stem, column, metric, title in (("fig9_reward_box", "return", "return", "Fig. 9: reward per episode"),
                                        ("fig10_steps_box", "steps", "steps", "Fig. 10: steps per episode")):
        samples = episode_samples(runs, column, last)
        fig, axes = _grid(1, len(layouts), height=4.0)
        for j, layout in enumerate(layouts):
            ax = axes[0, j]
            names = [a for a in algorithms if len(samples.get(layout, {}).get(a, []))]
            if not names:
                ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes, color="grey")
                continue
            data = [samples[layout][a] for a in names]
            parts = ax.boxplot(data, tick_labels=names, showmeans=True, patch_artist=True, showfliers=True,
                               flierprops={"markersize": 2, "alpha": 0.3, "rasterized": True})
            for patch, a in zip(parts["boxes"], names):
                patch.set_facecolor(colors[a])
                patch.set_alpha(0.35)
            seed_means = {r["algorithm"]: [] for r in analysis["seed_rows"]}
            for r in analysis["seed_rows"]:
                if r["layout"] == layout and math.isfinite(r[metric]):
                    seed_means[r["algorithm"]].append(r[metric])
            for k, a in enumerate(names, start=1):
                values = seed_means.get(a, [])
                ax.scatter(np.full(len(values), k) + np.linspace(-0.12, 0.12, len(values)), values, s=22,
                           color="black", marker="D", zorder=4, label="seed means" if k == 1 else None)
            ax.set_title(layout, fontsize=10)
            ax.set_ylabel(f"{column} per episode", fontsize=8)
            ax.text(0.0, -0.12, _annotation(analysis, layout, metric), transform=ax.transAxes, fontsize=7,
                    va="top", ha="left", family="monospace")
        fig.suptitle(f"{title}: episodes of each run's window pooled over seeds (descriptive); tests at seed level",
                     fontsize=10, y=1 - 0.02 / fig.get_figheight())
        files = _finish(fig, axes, out / stem, formats)
        window = f"the last {last} episodes of each run" if last > 0 else "every episode of each run"
        caption = (f"{title.split(': ')[1].capitalize()} over {window}, pooled over seeds: a descriptive picture "
                   "(episodes of one run are not independent). Diamonds are the per-seed means the tests use; the "
                   "annotation gives the seed-level Welch t-test, Holm-adjusted over the pairs of algorithms.")
        figures.append({"id": stem, "title": title, "caption": caption, "files": files})


def _team_figure(analysis, layouts, algorithms, colors, out: Path, formats, figures: list) -> None:
    """Greedy success, collision-free success and team success side by side, one dot per seed and the mean, for
    the runs that walked with the handler (issue 16); nothing when none did."""
    rows = [r for r in analysis["seed_rows"] if math.isfinite(r.get("eval_team_success_rate", math.nan))]
    if not rows:
        return
    metrics = (("eval_success_rate", "success"), ("eval_collision_free_success_rate", "collision-free"),
               ("eval_team_success_rate", "team"))
    fig, axes = _grid(1, len(layouts), height=3.6)
    for j, layout in enumerate(layouts):
        ax = axes[0, j]
        names = [a for a in algorithms if any(r["layout"] == layout and r["algorithm"] == a for r in rows)]
        width = 0.8 / max(len(names), 1)
        for k, algo in enumerate(names):
            mine = [r for r in rows if r["layout"] == layout and r["algorithm"] == algo]
            for m, (metric, _) in enumerate(metrics):
                values = np.array([r[metric] for r in mine], dtype=float)
                x = m - 0.4 + width * (k + 0.5)
                ax.bar(x, np.nanmean(values), width * 0.9, color=colors[algo], alpha=0.35,
                       label=algo if m == 0 else None)
                ax.scatter(np.full(len(values), x), values, s=14, color="black", zorder=3)
        ax.set_xticks(range(len(metrics)), [label for _, label in metrics])
        ax.set_ylim(0, 1.05)
        ax.set_title(layout, fontsize=10)
        ax.set_ylabel("greedy rate (final policy)", fontsize=8)
        ax.legend(fontsize=7)
    fig.suptitle("With the handler: success, collision-free success and team success", fontsize=10,
                 y=1 - 0.02 / fig.get_figheight())
    files = _finish(fig, axes, out / "fig11_team", formats)
    figures.append({"id": "fig11_team", "title": "Team success (the handler)", "files": files, "caption": (
        "Final greedy evaluation per seed (dots) and the mean over seeds (bars): the dog's success, its "
        "collision-free success, and team success (the handler near the goal when the dog arrived, and no "
        "handler collision).")})


def _annotation(analysis, layout: str, metric: str) -> str:
    test = analysis.get("tests", {}).get(layout, {}).get(metric)
    if not test or not test["pairs"]:
        return "seed-level tests: need two algorithms"
    lines = ["seed-level Welch t (Holm p):"]
    for p in test["pairs"]:
        w = p["welch"]
        if math.isfinite(w["p_holm"]):
            lines.append(f"{p['a']} - {p['b']}: diff {p['diff']:+.3g}, t={w['t']:.2f}, p={w['p_holm']:.3g}")
        else:
            lines.append(f"{p['a']} - {p['b']}: diff {p['diff']:+.3g}, n too small")
    return "\n".join(lines)


def make_figures(out: str | Path, analysis: Mapping[str, Any] | None = None, window: int = 50,
                 formats: Sequence[str] = ("png", "svg")) -> list[dict[str, Any]]:
    """Write every study figure to ``<out>/figures/`` and return ``[{id, title, caption, files: {fmt: path}}]``.

    ``analysis`` is :func:`guidedog.analysis.statistics.analyse`'s result (computed here when None)."""
    out = Path(out)
    if analysis is None:
        analysis = analyse(out)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    algorithms, layouts = list(analysis["algorithms"]), list(analysis["layouts"])
    if not algorithms or not layouts:
        return []
    curves = _Curves(analysis["_runs"], window)
    colors = _colors(algorithms)
    figures: list[dict[str, Any]] = []
    _time_series(curves, layouts, algorithms, colors, fig_dir, formats, figures)
    _box_figures(analysis, layouts, algorithms, colors, fig_dir, formats, figures)
    _team_figure(analysis, layouts, algorithms, colors, fig_dir, formats, figures)
    order = ["fig4", "fig5", "fig6", "fig7", "fig8", "fig9", "fig10", "fig11"]
    figures.sort(key=lambda f: (order.index(f["id"].split("_")[0]), f["id"]))
    return figures
