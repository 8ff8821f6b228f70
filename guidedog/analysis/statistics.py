"""Statistics of a comparison study: per-seed aggregation first, then tests across algorithms per layout.

Why per seed: the episodes of one run share one policy's learning history, so they are not independent samples;
treating thousands of episodes as n (as the thesis's box plots did) makes any difference "significant". Every
test here takes one number per run (seed): a metric over the last ``last`` episodes of the run (or the whole run
when ``last`` is 0 or the run is shorter) or the run's final greedy evaluation from ``summary.json``.

Tests (scipy.stats): Welch's ANOVA (``f_oneway(equal_var=False)``, Welch's t-test when there are two algorithms)
and Kruskal-Wallis across all algorithms of a layout; pairwise Welch t-tests and Mann-Whitney U (Wilcoxon
rank-sum) tests with Holm's correction within each (layout, metric) family; and the rliable method at seed level:
the interquartile mean (IQM, ``trim_mean(x, 0.25)``) and the probability of improvement P(X > Y), each with a
stratified percentile bootstrap 95% CI (runs resampled within each layout; rliable itself needs ``arch<8``,
which does not import here). The episode-level tables feed descriptive box plots only.

Where scipy computes a number, it is scipy's: Welch's t, degrees of freedom and the CI of the difference of means
come from ``ttest_ind(equal_var=False)`` (its ``.df`` and ``.confidence_interval()``), the CI of a mean from
``t.interval``. The stratified bootstrap (IQM, probability of improvement) is this module's own, vectorised:
rliable's definitions, checked against scipy's ``trim_mean`` / ``bootstrap`` / ``mannwhitneyu`` in the tests.

Everything returns plain dicts and lists (NaN where a number is undefined; :func:`guidedog.logging.to_jsonable`
for JSON).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from guidedog.logging.records import read_columns

ALPHA = 0.05

#: metric key -> (label in words, higher is better). Keys without ``eval_`` are over the training window.
METRICS: dict[str, tuple[str, bool]] = {
    "return": ("mean return per episode", True),
    "success_rate": ("success rate", True),
    "spl": ("SPL", True),
    "steps": ("steps per episode", False),
    "steps_to_goal": ("mean steps to the goal (successful episodes)", False),
    "median_steps_to_goal": ("median steps to the goal (successful episodes)", False),
    "collisions": ("collisions per episode", False),
    "fell": ("falls per episode", False),
    "timed_out": ("time-outs per episode", False),
    # the handler's (issue 16): NaN for runs without it; the report shows them only where some run has them
    "team_success_rate": ("team success rate (dog and handler)", True),
    "handler_collisions": ("handler collisions per episode", False),
    "eval_success_rate": ("greedy success rate", True),
    "eval_collision_free_success_rate": ("greedy collision-free success rate", True),
    "eval_team_success_rate": ("greedy team success rate (dog and handler)", True),
    "eval_handler_collisions": ("greedy handler collisions per episode", False),
    "eval_near_misses": ("greedy near misses per episode", False),
    "eval_handler_min_clearance": ("greedy handler minimum clearance (m)", True),
    "eval_handler_smoothness": ("greedy handler path heading change (rad/m)", False),
    "eval_peak_tension": ("greedy peak harness tension (m)", False),
    "eval_spl": ("greedy SPL", True),
    "eval_return": ("greedy return per episode", True),
    "eval_steps": ("greedy steps per episode", False),
    "eval_median_steps_to_goal": ("greedy median steps to the goal", False),
    "eval_collisions": ("greedy collisions per episode", False),
    "eval_fell": ("greedy falls per episode", False),
    "eval_timed_out": ("greedy time-outs per episode", False),
}
#: the metrics tested across algorithms (each a Holm family per layout)
TESTED = ("return", "success_rate", "spl", "steps", "collisions", "eval_success_rate", "eval_return")
#: eval_* metric -> its key in summary.json's "final_greedy_eval" (the per-episode means, named as the records)
_EVAL_KEYS = {key: key.removeprefix("eval_") for key in METRICS if key.startswith("eval_")}
#: summary.json's greedy-evaluation keys before they were named like the episode records' columns
_OLD_EVAL_KEYS = {"fell": "falls", "timed_out": "timeouts"}


# ---------------------------------------------------------------------------------------------------- loading
def load_runs(out: str | Path) -> list[dict[str, Any]]:
    """Every run folder directly under the study folder ``out`` (one holding config.json, episodes.csv,
    summary.json or error.txt), sorted by (algorithm, layout, seed).

    Each: ``name``, ``dir``, ``algorithm``, ``layout``, ``seed``, ``status`` ("finished" with summary.json,
    "failed" with error.txt, else "unfinished"), ``records`` (episodes.csv columns, {} if none), ``summary``
    (summary.json or None) and ``error`` (the last line of error.txt or None).
    """
    runs = []
    for folder in sorted(p for p in Path(out).iterdir() if p.is_dir()):
        files = {name: folder / name for name in ("config.json", "episodes.csv", "summary.json", "error.txt")}
        if not any(p.exists() for p in files.values()):
            continue
        summary = _read_json(files["summary.json"])
        config = _read_json(files["config.json"]) or {}
        records = read_columns(files["episodes.csv"]) if files["episodes.csv"].exists() else {}
        meta = summary or config
        algorithm, layout, seed = meta.get("algorithm"), meta.get("layout"), meta.get("seed")
        if records and len(records.get("episode", [])):
            algorithm = algorithm or str(records["algorithm"][0])
            layout = str(records["layout"][0]) if "layout" in records else layout
            seed = seed if seed is not None else int(records["seed"][0])
        if algorithm is None or layout is None or seed is None:
            algorithm, layout, seed = _parse_name(folder.name)
        error = None
        if files["error.txt"].exists():
            lines = [ln for ln in files["error.txt"].read_text(errors="replace").splitlines() if ln.strip()]
            error = lines[-1] if lines else "failed"
        status = "finished" if summary is not None else ("failed" if error else "unfinished")
        runs.append({"name": folder.name, "dir": str(folder), "algorithm": str(algorithm),
                     "layout": Path(str(layout)).stem, "seed": int(seed), "status": status, "records": records,
                     "summary": summary, "error": error})
    return sorted(runs, key=lambda r: (r["algorithm"], r["layout"], r["seed"]))


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _parse_name(name: str) -> tuple[str, str, int]:
    """``<algorithm>_<layout>_s<seed>`` (the runner's folder names); the layout may contain underscores."""
    algo, _, rest = name.partition("_")
    layout, _, seed = rest.rpartition("_s")
    return algo, layout or rest, int(seed) if seed.isdigit() else -1


# ---------------------------------------------------------------------------------------------------- per run
def window_of(n_episodes: int, last: int) -> tuple[int, str]:
    """(first index, words) of the episodes a run's metrics are computed over."""
    if last <= 0 or n_episodes <= last:
        return 0, f"all {n_episodes} episodes"
    return n_episodes - last, f"last {last} of {n_episodes} episodes"


def run_metrics(run: Mapping[str, Any], last: int = 100) -> dict[str, Any]:
    """One run's numbers: training metrics over its last ``last`` episodes (all if 0 or fewer) and its final
    greedy evaluation (``eval_*``, NaN if the run has no summary.json)."""
    rec = run.get("records") or {}
    n = len(rec.get("episode", []))
    start, words = window_of(n, last)
    row: dict[str, Any] = {"algorithm": run["algorithm"], "layout": run["layout"], "seed": run["seed"],
                           "episodes": n, "window": words, "window_episodes": n - start,
                           "frames": float((run.get("summary") or {}).get("frames")
                                           or (rec["frames"][-1] if n else math.nan))}

    def col(name: str) -> np.ndarray:
        values = rec.get(name)
        return np.asarray(values[start:], dtype=float) if values is not None and n else np.array([])

    success = col("reached_goal") > 0.5
    steps = col("steps")
    goal_steps = steps[success] if len(steps) == len(success) else np.array([])
    row.update({
        "return": _mean(col("return")), "success_rate": _mean(success.astype(float)), "spl": _mean(col("spl")),
        "steps": _mean(steps), "steps_to_goal": _mean(goal_steps),
        "median_steps_to_goal": float(np.median(goal_steps)) if len(goal_steps) else math.nan,
        "collisions": _mean(col("collisions")), "fell": _mean(col("fell")), "timed_out": _mean(col("timed_out")),
        "team_success_rate": _mean(col("team_success")), "handler_collisions": _mean(col("handler_collisions")),
    })
    final = ((run.get("summary") or {}).get("final_greedy_eval")) or {}
    for key, name in _EVAL_KEYS.items():
        value = final.get(name, final.get(_OLD_EVAL_KEYS.get(name, name)))  # older run folders: "falls", "timeouts"
        row[key] = float(value) if value is not None else math.nan
    row["eval_episodes"] = int(final.get("episodes", 0) or 0)
    return row


def _mean(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(x.mean()) if len(x) else math.nan


def seed_table(runs: Sequence[Mapping[str, Any]], last: int = 100) -> list[dict[str, Any]]:
    """:func:`run_metrics` of every finished run: the one-number-per-seed table all tests use."""
    return [run_metrics(r, last) for r in runs if r["status"] == "finished"]


def group(rows: Sequence[Mapping[str, Any]], metric: str) -> dict[str, dict[str, np.ndarray]]:
    """{layout: {algorithm: per-seed values (finite only)}} for one metric."""
    out: dict[str, dict[str, list[float]]] = {}
    for r in rows:
        value = float(r.get(metric, math.nan))
        bucket = out.setdefault(r["layout"], {}).setdefault(r["algorithm"], [])
        if math.isfinite(value):
            bucket.append(value)
    return {lay: {a: np.array(v) for a, v in algos.items()} for lay, algos in out.items()}


# ---------------------------------------------------------------------------------------------------- estimates
def describe(x: Sequence[float], confidence: float = 0.95) -> dict[str, float]:
    """n, mean, SD and the t-based CI of the mean across seeds (``scipy.stats.t.interval``; NaN CI when n < 2, a
    zero-width CI when every seed has the same value)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        return {"n": 0, "mean": math.nan, "sd": math.nan, "ci_low": math.nan, "ci_high": math.nan}
    mean = float(x.mean())
    if n < 2:
        return {"n": 1, "mean": mean, "sd": math.nan, "ci_low": math.nan, "ci_high": math.nan}
    sd = float(x.std(ddof=1))
    if sd == 0:  # scipy gives NaN for scale 0; no spread across seeds is a point, not an unknown
        return {"n": n, "mean": mean, "sd": 0.0, "ci_low": mean, "ci_high": mean}
    low, high = stats.t.interval(confidence, n - 1, loc=mean, scale=sd / math.sqrt(n))
    return {"n": n, "mean": mean, "sd": sd, "ci_low": float(low), "ci_high": float(high)}


def bootstrap_mean_ci(x: Sequence[float], reps: int = 10_000, seed: int = 0,
                      confidence: float = 0.95) -> dict[str, float]:
    """Mean across seeds with a percentile-bootstrap CI of the mean (NaNs dropped; one value: a zero-width CI,
    none: NaN). For the benchmarks' few-seed tables, where a t interval's normality is a guess."""
    x = np.asarray(x, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"n": 0, "mean": math.nan, "ci_low": math.nan, "ci_high": math.nan}
    means = x[np.random.default_rng(seed).integers(0, len(x), size=(reps, len(x)))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - confidence) / 2, (1 + confidence) / 2])
    return {"n": len(x), "mean": float(x.mean()), "ci_low": float(lo), "ci_high": float(hi)}


def iqm(x: Sequence[float]) -> float:
    """Interquartile mean: the mean of the middle 50% (``trim_mean(x, 0.25)``), robust to an outlier seed."""
    x = np.asarray(x, dtype=float).ravel()
    return float(stats.trim_mean(x, 0.25)) if len(x) else math.nan


def _iqm_rows(samples: np.ndarray) -> np.ndarray:
    """IQM of each row of a [B, n] array, the same trimming as ``trim_mean(row, 0.25)``."""
    n = samples.shape[1]
    cut = int(0.25 * n)
    part = np.sort(samples, axis=1)[:, cut:n - cut]
    return part.mean(axis=1)


def _resample(strata: Sequence[np.ndarray], reps: int, rng: np.random.Generator) -> np.ndarray:
    """[reps, sum n_s]: each stratum's runs resampled with replacement within the stratum, concatenated."""
    parts = [s[rng.integers(0, len(s), size=(reps, len(s)))] for s in strata]
    return np.concatenate(parts, axis=1)


def iqm_ci(strata: Sequence[Sequence[float]] | np.ndarray, reps: int = 2000, seed: int = 0,
           confidence: float = 0.95) -> dict[str, float]:
    """IQM over all runs of all strata (layouts) with a stratified percentile bootstrap CI (rliable's method).

    ``strata`` is one array of per-seed values per layout, or a single array (one stratum). The CI is NaN when
    fewer than 2 runs (nothing to resample).

    The same maths as rliable (Agarwal et al. 2021; ``rliable.metrics.aggregate_iqm`` with
    ``rliable.library.get_interval_estimates``): the point estimate is ``scipy.stats.trim_mean(scores, 0.25,
    axis=None)`` over every run of every stratum (rliable's ``num_runs x num_tasks`` matrix flattened); each
    bootstrap replicate draws, within each stratum independently, as many runs as it has with replacement
    (rliable's ``StratifiedBootstrap`` without ``task_bootstrap``) and takes the IQM of all drawn runs; the CI is
    the ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of the replicates (rliable's default
    ``method="percentile"``). Unlike rliable's matrix, strata may hold different numbers of runs (a failed
    seed). Kept here because rliable needs ``arch<8``, which does not import beside pandas 3; the tests check it
    against ``scipy.stats.bootstrap(method="percentile")`` and a plain loop of rliable's definition."""
    strata = _as_strata(strata)
    pooled = np.concatenate(strata) if strata else np.array([])
    point = iqm(pooled)
    if len(pooled) < 2:
        return {"n": len(pooled), "iqm": point, "ci_low": math.nan, "ci_high": math.nan}
    boot = _iqm_rows(_resample(strata, reps, np.random.default_rng(seed)))
    lo, hi = np.quantile(boot, [(1 - confidence) / 2, (1 + confidence) / 2])
    return {"n": len(pooled), "iqm": point, "ci_low": float(lo), "ci_high": float(hi)}


def _as_strata(strata) -> list[np.ndarray]:
    if isinstance(strata, np.ndarray) and strata.ndim == 1:
        strata = [strata]
    elif len(strata) and np.isscalar(strata[0]):
        strata = [np.asarray(strata, dtype=float)]
    out = [np.asarray(s, dtype=float) for s in strata]
    return [s[np.isfinite(s)] for s in out if len(s[np.isfinite(s)])]


def probability_of_improvement(x: Sequence[float], y: Sequence[float], higher_is_better: bool = True) -> float:
    """P(X > Y) for a random run of X and one of Y (ties count half): the Mann-Whitney U statistic / (n m), as
    rliable's ``probability_of_improvement`` computes it per task (``scipy.stats.mannwhitneyu(x, y).statistic /
    (n m)``, 0.5 for identical samples). With ``higher_is_better=False``, P(X < Y)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if not len(x) or not len(y):
        return math.nan
    diff = x[:, None] - y[None, :]
    if not higher_is_better:
        diff = -diff
    return float(((diff > 0) + 0.5 * (diff == 0)).mean())


def _poi_rows(xb: np.ndarray, yb: np.ndarray, higher_is_better: bool) -> np.ndarray:
    diff = xb[:, :, None] - yb[:, None, :]
    if not higher_is_better:
        diff = -diff
    return ((diff > 0) + 0.5 * (diff == 0)).mean(axis=(1, 2))


def poi_ci(xs: Sequence[Sequence[float]] | np.ndarray, ys: Sequence[Sequence[float]] | np.ndarray,
           higher_is_better: bool = True, reps: int = 2000, seed: int = 0,
           confidence: float = 0.95) -> dict[str, float]:
    """Probability of improvement of X over Y averaged over strata (layouts), with a stratified percentile
    bootstrap CI (rliable's ``StratifiedIndependentBootstrap``: runs of X and of Y resampled independently within
    each stratum, the replicate's P averaged over strata). ``xs`` and ``ys`` are aligned lists of per-layout
    arrays, or single arrays."""
    xs, ys = _as_strata_pairs(xs, ys)
    if not xs:
        return {"p": math.nan, "ci_low": math.nan, "ci_high": math.nan}
    point = float(np.mean([probability_of_improvement(x, y, higher_is_better) for x, y in zip(xs, ys)]))
    rng = np.random.default_rng(seed)
    boot = np.zeros(reps)
    for x, y in zip(xs, ys):
        xb = x[rng.integers(0, len(x), size=(reps, len(x)))]
        yb = y[rng.integers(0, len(y), size=(reps, len(y)))]
        boot += _poi_rows(xb, yb, higher_is_better)
    boot /= len(xs)
    lo, hi = np.quantile(boot, [(1 - confidence) / 2, (1 + confidence) / 2])
    return {"p": point, "ci_low": float(lo), "ci_high": float(hi)}


def _as_strata_pairs(xs, ys) -> tuple[list[np.ndarray], list[np.ndarray]]:
    one = isinstance(xs, np.ndarray) and xs.ndim == 1 or (len(xs) and np.isscalar(xs[0]))
    if one:
        xs, ys = [xs], [ys]
    pairs = [(np.asarray(x, float), np.asarray(y, float)) for x, y in zip(xs, ys)]
    pairs = [(x[np.isfinite(x)], y[np.isfinite(y)]) for x, y in pairs]
    pairs = [(x, y) for x, y in pairs if len(x) and len(y)]
    return [p[0] for p in pairs], [p[1] for p in pairs]


# ---------------------------------------------------------------------------------------------------- tests
def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values (NaNs stay NaN and do not count as tests)."""
    p = np.asarray(pvalues, dtype=float)
    out = np.full(len(p), np.nan)
    idx = np.flatnonzero(np.isfinite(p))
    m = len(idx)
    if not m:
        return out.tolist()
    order = idx[np.argsort(p[idx], kind="stable")]
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out.tolist()


def welch(x: Sequence[float], y: Sequence[float], confidence: float = 0.95) -> dict[str, Any]:
    """Welch's unequal-variance t-test of mean(x) vs mean(y), all from ``scipy.stats.ttest_ind(equal_var=False)``:
    ``t``, ``df`` (Welch-Satterthwaite), two-sided ``p`` and ``ci_low`` / ``ci_high``, the CI of
    mean(x) - mean(y). ``note`` says why a result is NaN."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    res = {"t": math.nan, "df": math.nan, "p": math.nan, "ci_low": math.nan, "ci_high": math.nan, "note": ""}
    if len(x) < 2 or len(y) < 2:
        res["note"] = f"n too small for a t-test (n = {len(x)} and {len(y)}; needs at least 2 seeds each)"
        return res
    if np.var(x) == 0 and np.var(y) == 0:
        res["note"] = ("the same value in every seed of both: nothing to test" if x[0] == y[0] else
                       "no variance across seeds in either group: a t-test is undefined")
        return res
    with warnings.catch_warnings():  # scipy warns of "precision loss" when one group is constant: Welch is fine
        warnings.simplefilter("ignore", RuntimeWarning)
        r = stats.ttest_ind(x, y, equal_var=False)
        ci = r.confidence_interval(confidence)
    res.update(t=float(r.statistic), df=float(r.df), p=float(r.pvalue), ci_low=float(ci.low),
               ci_high=float(ci.high))
    return res


def mann_whitney(x: Sequence[float], y: Sequence[float]) -> dict[str, Any]:
    """Two-sided Mann-Whitney U (Wilcoxon rank-sum) test; ``note`` flags samples too small to ever reach p < 0.05
    (the smallest two-sided exact p is 2 / C(n+m, n): 0.1 for 3 vs 3 seeds)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    res = {"u": math.nan, "p": math.nan, "min_p": math.nan, "note": ""}
    if not len(x) or not len(y):
        res["note"] = "no runs in one group"
        return res
    res["min_p"] = min(1.0, 2.0 / math.comb(len(x) + len(y), len(x)))
    if res["min_p"] >= ALPHA:
        res["note"] = (f"n too small: with {len(x)} and {len(y)} seeds the rank-sum test cannot reach p < {ALPHA} "
                       f"(smallest possible p = {res['min_p']:.2g})")
    if np.ptp(np.concatenate([x, y])) == 0:
        res.update(u=len(x) * len(y) / 2, p=1.0)
        res["note"] = res["note"] or "all values equal"
        return res
    r = stats.mannwhitneyu(x, y, alternative="two-sided")
    res.update(u=float(r.statistic), p=float(r.pvalue))
    return res


def omnibus(groups: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Across all algorithms of one layout: Welch's ANOVA (= Welch's t-test for two; F = t²) and Kruskal-Wallis."""
    samples = [np.asarray(v, float) for v in groups.values() if len(v)]
    res: dict[str, Any] = {"k": len(samples), "welch_f": math.nan, "welch_p": math.nan, "kruskal_h": math.nan,
                           "kruskal_p": math.nan, "note": ""}
    if len(samples) < 2:
        res["note"] = "fewer than two algorithms with runs"
        return res
    if min(len(s) for s in samples) < 2:
        res["note"] = "n too small for Welch's ANOVA (needs at least 2 seeds per algorithm)"
    elif np.ptp(np.concatenate(samples)) == 0:
        res["note"] = "the same value in every run: nothing to test"
    elif all(np.var(s) > 0 for s in samples):
        r = stats.f_oneway(*samples, equal_var=False)
        res.update(welch_f=float(r.statistic), welch_p=float(r.pvalue))
    else:
        res["note"] = "an algorithm has no variance across seeds: Welch's ANOVA is undefined"
    if np.ptp(np.concatenate(samples)) > 0:
        r = stats.kruskal(*samples)
        res.update(kruskal_h=float(r.statistic), kruskal_p=float(r.pvalue))
    return res


def compare(groups: Mapping[str, np.ndarray], higher_is_better: bool = True, reps: int = 2000,
            seed: int = 0) -> dict[str, Any]:
    """All tests for one (layout, metric): the omnibus tests and every pair of algorithms (Welch t and
    Mann-Whitney U, each Holm-adjusted over the pairs; difference of means; probability of improvement with a
    bootstrap CI). Pairs are ordered by the algorithms' order in ``groups``."""
    names = [a for a, v in groups.items() if len(v)]
    pairs = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            x, y = np.asarray(groups[a], float), np.asarray(groups[b], float)
            w, u = welch(x, y), mann_whitney(x, y)
            pairs.append({"a": a, "b": b, "n_a": len(x), "n_b": len(y), "mean_a": float(x.mean()),
                          "mean_b": float(y.mean()), "diff": float(x.mean() - y.mean()), "welch": w,
                          "mann_whitney": u,
                          "poi": poi_ci(x, y, higher_is_better, reps=reps, seed=seed)})
    for key in ("welch", "mann_whitney"):
        for pair, adj in zip(pairs, holm([p[key]["p"] for p in pairs])):
            pair[key]["p_holm"] = adj
    return {"omnibus": omnibus({a: groups[a] for a in names}), "pairs": pairs,
            "higher_is_better": higher_is_better}


# ---------------------------------------------------------------------------------------------------- episodes
def episode_samples(runs: Sequence[Mapping[str, Any]], column: str, last: int = 100
                    ) -> dict[str, dict[str, np.ndarray]]:
    """{layout: {algorithm: every episode's ``column`` in each run's window, runs pooled}}: descriptive only
    (box plots); episodes are not independent samples."""
    out: dict[str, dict[str, list[np.ndarray]]] = {}
    for r in runs:
        rec = r.get("records") or {}
        values = rec.get(column)
        if values is None or not len(values) or r["status"] != "finished":
            continue
        start, _ = window_of(len(values), last)
        out.setdefault(r["layout"], {}).setdefault(r["algorithm"], []).append(np.asarray(values[start:], float))
    return {lay: {a: np.concatenate(v) for a, v in algos.items()} for lay, algos in out.items()}


def box_stats(x: Sequence[float]) -> dict[str, float]:
    """Median, quartiles, 1.5 IQR whiskers, mean and n of a sample (matplotlib's box-plot convention)."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not len(x):
        return {"n": 0}
    q1, med, q3 = np.percentile(x, [25, 50, 75])
    lo_fence, hi_fence = q1 - 1.5 * (q3 - q1), q3 + 1.5 * (q3 - q1)
    inside = x[(x >= lo_fence) & (x <= hi_fence)]
    return {"n": len(x), "mean": float(x.mean()), "median": float(med), "q1": float(q1), "q3": float(q3),
            "whisker_low": float(inside.min()), "whisker_high": float(inside.max()),
            "min": float(x.min()), "max": float(x.max())}


def episode_table(runs: Sequence[Mapping[str, Any]], last: int = 100,
                  order: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Per layout x algorithm (in ``order``): box-plot statistics of reward and steps per episode, pooled over
    seeds (descriptive, the thesis's Figs. 9-10)."""
    rewards, steps = episode_samples(runs, "return", last), episode_samples(runs, "steps", last)
    rows = []
    for layout in sorted(rewards):
        names = [a for a in (order or []) if a in rewards[layout]]
        for algo in names + sorted(a for a in rewards[layout] if a not in names):
            rows.append({"layout": layout, "algorithm": algo, "return": box_stats(rewards[layout][algo]),
                         "steps": box_stats(steps.get(layout, {}).get(algo, []))})
    return rows


# ---------------------------------------------------------------------------------------------------- study
def analyse(out: str | Path, last: int = 100, reps: int = 2000, seed: int = 0,
            algorithms: Sequence[str] | None = None, metrics: Sequence[str] = TESTED) -> dict[str, Any]:
    """The whole analysis of a study folder: run statuses, the per-seed table, mean ± CI and IQM ± bootstrap CI
    per (layout, algorithm, metric), IQMs and probabilities of improvement pooled over layouts (stratified),
    the tests per (layout, metric), and the episode-level box-plot table. ``algorithms`` fixes their order."""
    runs = load_runs(out)
    rows = seed_table(runs, last)
    found = sorted({r["algorithm"] for r in rows})
    order = [a for a in (algorithms or []) if a in found] + [a for a in found if a not in (algorithms or [])]
    layouts = sorted({r["layout"] for r in rows})
    summary: dict[str, dict[str, dict[str, Any]]] = {}
    for metric in METRICS:
        grouped = group(rows, metric)
        for layout in layouts:
            for algo in order:
                values = grouped.get(layout, {}).get(algo, np.array([]))
                cell = describe(values)
                cell.update({f"iqm_{k}": v for k, v in iqm_ci(values, reps=reps, seed=seed).items() if k != "n"})
                summary.setdefault(layout, {}).setdefault(algo, {})[metric] = cell
    tests: dict[str, dict[str, Any]] = {}
    pooled: dict[str, dict[str, Any]] = {}
    for metric in metrics:
        grouped = group(rows, metric)
        higher = METRICS[metric][1]
        for layout in layouts:
            ordered = {a: grouped.get(layout, {}).get(a, np.array([])) for a in order}
            tests.setdefault(layout, {})[metric] = compare(ordered, higher, reps=reps, seed=seed)
        if len(layouts) > 1:  # rliable-style aggregate over layouts, stratified by layout
            per_algo = {a: [grouped.get(lay, {}).get(a, np.array([])) for lay in layouts] for a in order}
            entry: dict[str, Any] = {"iqm": {a: iqm_ci(v, reps=reps, seed=seed) for a, v in per_algo.items()},
                                     "poi": []}
            for i, a in enumerate(order):
                for b in order[i + 1:]:
                    entry["poi"].append({"a": a, "b": b, **poi_ci(per_algo[a], per_algo[b], higher, reps, seed)})
            pooled[metric] = entry
    return {
        "last": last, "algorithms": order, "layouts": layouts, "reps": reps,
        "runs": [{k: r[k] for k in ("name", "algorithm", "layout", "seed", "status", "error")} for r in runs],
        "seed_rows": rows, "summary": summary, "tests": tests, "pooled": pooled,
        "episodes": episode_table(runs, last, order), "_runs": runs,
    }
