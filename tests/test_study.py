"""The comparison study: statistics on synthetic data, figures and report from a fake study folder, the runner end
to end on a tiny budget (resume, restart, failure isolation, fail-fast errors)."""

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from run_checks import StopAt, assert_same_modules, timeless_rows  # tests/run_checks.py
from scipy import stats
from scripts import load_recipe  # tests/scripts.py

from guidedog.algorithms import get_algorithm
from guidedog.analysis import statistics as st
from guidedog.analysis.figures import band, rolling_median, trailing_mean
from guidedog.analysis.report import markdown_to_html, write_report
from guidedog.analysis.study import StudyConfig, StudyError, execute, mark_resumable, plan, run_study
from guidedog.config import apply_overrides, parse_cli
from guidedog.logging import EpisodeRecorder, to_jsonable
from guidedog.training import train


# ---------------------------------------------------------------------------------------------------- statistics
def test_holm_matches_hand_computation():
    assert st.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    adjusted = st.holm([0.02, float("nan"), 0.5])
    assert adjusted[0] == pytest.approx(0.04) and math.isnan(adjusted[1]) and adjusted[2] == pytest.approx(0.5)


def test_planted_difference_is_detected():
    rng = np.random.default_rng(1)
    groups = {"a": rng.normal(0, 1, 10), "b": rng.normal(0, 1, 10), "c": rng.normal(2, 1, 10)}
    result = st.compare(groups, higher_is_better=True, reps=500)
    pairs = {(p["a"], p["b"]): p for p in result["pairs"]}
    for pair in (("a", "c"), ("b", "c")):
        p = pairs[pair]
        assert p["welch"]["p_holm"] < 0.05 and p["mann_whitney"]["p_holm"] < 0.05
        assert p["poi"]["ci_high"] < 0.5  # a beats c rarely, and the CI excludes "no difference"
    assert result["omnibus"]["welch_p"] < 0.05 and result["omnibus"]["kruskal_p"] < 0.05
    # over repeated studies: the power of the Holm-adjusted test and P(c > a), whose true value is
    # Phi(2 / sqrt(2)) = 0.92 for a 2-SD shift
    detected, poi = [], []
    for _ in range(100):
        groups = {"a": rng.normal(0, 1, 10), "b": rng.normal(0, 1, 10), "c": rng.normal(2, 1, 10)}
        pairs = {(p["a"], p["b"]): p for p in st.compare(groups, reps=50)["pairs"]}
        detected.append(pairs[("a", "c")]["welch"]["p_holm"] < 0.05)
        poi.append(st.probability_of_improvement(groups["c"], groups["a"]))
        assert st.probability_of_improvement(groups["a"], groups["c"], higher_is_better=False) == poi[-1]
    assert np.mean(detected) > 0.9 and np.mean(poi) > 0.9


def test_identical_distributions_are_not_flagged_beyond_nominal_rate():
    rng = np.random.default_rng(2)
    family, per_test, poi, omni = [], [], [], []
    for _ in range(200):
        groups = {k: rng.normal(5, 2, 10) for k in "abc"}
        result = st.compare(groups, reps=50)
        family.append(any(p["welch"]["p_holm"] < 0.05 for p in result["pairs"]))
        per_test += [p["welch"]["p"] < 0.05 for p in result["pairs"]]
        poi += [p["poi"]["p"] for p in result["pairs"]]
        omni.append(result["omnibus"]["kruskal_p"] < 0.05)
    assert np.mean(family) < 0.10  # Holm keeps the family-wise rate at or below 5%
    assert 0.01 < np.mean(per_test) < 0.10
    assert np.mean(omni) < 0.10
    assert abs(np.mean(poi) - 0.5) < 0.03


def test_iqm_bootstrap_ci_covers_the_true_iqm():
    rng = np.random.default_rng(3)
    # one stratum: N(3, 1) is symmetric, so its IQM is 3
    covered = [(lambda c: c["ci_low"] <= 3.0 <= c["ci_high"])(st.iqm_ci(rng.normal(3, 1, 10), reps=500, seed=i))
               for i in range(200)]
    assert np.mean(covered) > 0.8
    # two strata (layouts) with different means: the true IQM of the equal mixture, from a large sample
    true = stats.trim_mean(np.concatenate([rng.normal(0, 1, 500_000), rng.normal(4, 1, 500_000)]), 0.25)
    covered = []
    for i in range(100):
        c = st.iqm_ci([rng.normal(0, 1, 10), rng.normal(4, 1, 10)], reps=500, seed=i)
        covered.append(c["ci_low"] <= true <= c["ci_high"])
    assert np.mean(covered) > 0.8
    assert st.iqm([1, 2, 3, 4, 100]) == pytest.approx(3.0)  # the outlier seed is trimmed


def test_small_samples_say_so():
    w = st.welch([1.0], [2.0, 3.0])
    assert math.isnan(w["p"]) and "n too small" in w["note"]
    u = st.mann_whitney([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    assert u["min_p"] == pytest.approx(0.1) and "cannot reach" in u["note"]
    assert math.isnan(st.describe([1.0])["ci_low"])


def test_welch_is_scipys_and_matches_the_welch_satterthwaite_formula():
    x, y = np.array([1.0, 2.0, 3.0, 4.0]), np.array([2.0, 4.0, 7.0, 9.0, 12.0])
    w = st.welch(x, y)
    vx, vy = x.var(ddof=1) / len(x), y.var(ddof=1) / len(y)  # the textbook formulas, computed independently
    df = (vx + vy) ** 2 / (vx**2 / (len(x) - 1) + vy**2 / (len(y) - 1))
    t = (x.mean() - y.mean()) / math.sqrt(vx + vy)
    half = stats.t.ppf(0.975, df) * math.sqrt(vx + vy)
    assert w["df"] == pytest.approx(df) and w["df"] == pytest.approx(5.0143, abs=1e-4)
    assert w["t"] == pytest.approx(t) and w["p"] == pytest.approx(2 * stats.t.sf(abs(t), df))
    assert (w["ci_low"], w["ci_high"]) == pytest.approx((x.mean() - y.mean() - half, x.mean() - y.mean() + half))
    assert w["ci_low"] < 0 < w["ci_high"] and w["p"] > 0.05  # the CI covers 0 exactly when p > 0.05
    one_constant = st.welch([1.0, 1.0, 1.0], [2.0, 4.0, 7.0])  # Welch is defined when one group has spread
    assert one_constant["df"] == pytest.approx(2.0) and math.isfinite(one_constant["p"])


def test_describe_ci_is_the_t_interval():
    d = st.describe([1.0, 2.0, 3.0, 4.0, 5.0])  # mean 3, SD sqrt(2.5), t(0.975, 4) = 2.776445
    assert d["n"] == 5 and d["mean"] == 3.0 and d["sd"] == pytest.approx(math.sqrt(2.5))
    assert (d["ci_low"], d["ci_high"]) == pytest.approx((1.036757, 4.963243), abs=1e-6)
    same = st.describe([0.9, 0.9, 0.9])  # every seed equal: a point, not an unknown
    assert (same["ci_low"], same["ci_high"]) == (0.9, 0.9)
    assert st.describe([1.0, math.nan, 3.0])["n"] == 2


def test_band_matches_describe_column_by_column():
    rng = np.random.default_rng(5)
    matrix = rng.normal(size=(4, 6))
    matrix[0, 1] = matrix[1:, 2] = np.nan  # column 1: 3 seeds, column 2: one seed
    matrix[:, 3] = 2.0  # no spread
    mean, low, high = band(matrix)
    for j in range(matrix.shape[1]):
        d = st.describe(matrix[:, j])
        assert mean[j] == pytest.approx(d["mean"])
        if d["n"] < 2:
            assert math.isnan(low[j]) and math.isnan(high[j])
        else:
            assert (low[j], high[j]) == pytest.approx((d["ci_low"], d["ci_high"]))
    assert low[3] == high[3] == 2.0


def test_iqm_is_rliables_trimmed_mean():
    rng = np.random.default_rng(6)
    for n in range(1, 10):  # the vectorised replicate IQM trims exactly as scipy's trim_mean(x, 0.25)
        rows = rng.normal(size=(50, n))
        np.testing.assert_allclose(st._iqm_rows(rows), stats.trim_mean(rows, 0.25, axis=1))
    strata = [rng.normal(0, 1, 5), rng.normal(4, 1, 7)]  # rliable: trim_mean over all runs of all tasks
    assert st.iqm_ci(strata, reps=10)["iqm"] == pytest.approx(stats.trim_mean(np.concatenate(strata), 0.25))


def test_iqm_bootstrap_ci_agrees_with_scipy_and_rliables_stratified_bootstrap():
    rng = np.random.default_rng(7)
    x = rng.normal(3, 1, 12)
    ours = st.iqm_ci(x, reps=20_000, seed=0)
    ref = stats.bootstrap((x,), lambda s, axis: stats.trim_mean(s, 0.25, axis=axis), n_resamples=20_000,
                          method="percentile", confidence_level=0.95, random_state=np.random.default_rng(1))
    width = ref.confidence_interval.high - ref.confidence_interval.low
    assert ours["ci_low"] == pytest.approx(ref.confidence_interval.low, abs=0.05 * width)
    assert ours["ci_high"] == pytest.approx(ref.confidence_interval.high, abs=0.05 * width)
    # two strata of unequal size: rliable's StratifiedBootstrap (runs drawn within each task) as a plain loop
    strata = [rng.normal(0, 1, 6), rng.normal(4, 1, 9)]
    draw = np.random.default_rng(2)
    loop = [stats.trim_mean(np.concatenate([s[draw.integers(0, len(s), len(s))] for s in strata]), 0.25)
            for _ in range(20_000)]
    lo, hi = np.quantile(loop, [0.025, 0.975])
    ours = st.iqm_ci(strata, reps=20_000, seed=3)
    assert (ours["ci_low"], ours["ci_high"]) == pytest.approx((lo, hi), abs=0.05 * (hi - lo))
    unstratified = np.quantile(st._iqm_rows(np.concatenate(strata)[draw.integers(0, 15, (20_000, 15))]),
                               [0.025, 0.975])
    assert np.ptp(unstratified) > 1.2 * (hi - lo)  # stratifying matters here: the pooled bootstrap is wider


def test_probability_of_improvement_is_mann_whitney_u_over_nm():
    rng = np.random.default_rng(8)
    for _ in range(20):
        x, y = rng.integers(0, 5, 6).astype(float), rng.integers(0, 5, 4).astype(float)  # ties on purpose
        u = stats.mannwhitneyu(x, y).statistic
        assert st.probability_of_improvement(x, y) == pytest.approx(u / 24)
        assert st.probability_of_improvement(x, y, higher_is_better=False) == pytest.approx(
            stats.mannwhitneyu(y, x).statistic / 24)
    assert st.probability_of_improvement([1.0, 2.0], [1.0, 2.0]) == 0.5  # rliable: identical samples give 0.5
    # the bootstrap CI: rliable's StratifiedIndependentBootstrap (X and Y resampled apart, within each task)
    xs, ys = [rng.normal(1, 1, 5), rng.normal(0, 1, 8)], [rng.normal(0, 1, 6), rng.normal(0, 1, 8)]
    draw = np.random.default_rng(4)
    loop = [np.mean([st.probability_of_improvement(x[draw.integers(0, len(x), len(x))],
                                                   y[draw.integers(0, len(y), len(y))]) for x, y in zip(xs, ys)])
            for _ in range(5000)]
    lo, hi = np.quantile(loop, [0.025, 0.975])
    ours = st.poi_ci(xs, ys, reps=20_000, seed=5)
    assert ours["p"] == pytest.approx(np.mean([st.probability_of_improvement(x, y) for x, y in zip(xs, ys)]))
    assert (ours["ci_low"], ours["ci_high"]) == pytest.approx((lo, hi), abs=0.05)


def test_run_metrics_use_the_last_episodes_window():
    rec = {"episode": np.arange(1, 11), "frames": np.arange(1, 11) * 10.0, "return": np.r_[np.zeros(5), np.ones(5)],
           "steps": np.full(10, 7.0), "reached_goal": np.r_[np.zeros(5), np.ones(5)], "spl": np.full(10, 0.5),
           "collisions": np.zeros(10), "fell": np.zeros(10), "timed_out": np.r_[np.ones(5), np.zeros(5)]}
    run = {"algorithm": "q", "layout": "simple", "seed": 0, "records": rec, "summary": None}
    last = st.run_metrics(run, last=5)
    assert last["return"] == 1.0 and last["success_rate"] == 1.0 and last["window"] == "last 5 of 10 episodes"
    assert last["timed_out"] == 0.0 and st.run_metrics(run, last=0)["timed_out"] == 0.5
    whole = st.run_metrics(run, last=0)
    assert whole["return"] == 0.5 and whole["window"] == "all 10 episodes" and math.isnan(whole["eval_success_rate"])
    assert math.isnan(whole["eval_fell"]) and whole["fell"] == 0.0
    run["summary"] = {"final_greedy_eval": {"episodes": 10, "success_rate": 0.9, "fell": 0.1, "timed_out": 0.0}}
    assert st.run_metrics(run)["eval_fell"] == 0.1 and st.run_metrics(run)["eval_timed_out"] == 0.0
    run["summary"] = {"final_greedy_eval": {"episodes": 10, "success_rate": 0.9, "falls": 0.2, "timeouts": 0.3}}
    old = st.run_metrics(run)  # a run folder written before the keys were named like the records' columns
    assert old["eval_fell"] == 0.2 and old["eval_timed_out"] == 0.3


# ---------------------------------------------------------------------------------------------------- fake study
def fake_run(folder: Path, algo: str, layout: str, seed: int, level: float, rng, episodes: int = 60) -> None:
    """A run folder like training writes: config.json, episodes.csv (through the real recorder), summary.json."""
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({"algorithm": algo, "layout": layout, "seed": seed}))
    frames = 0
    with EpisodeRecorder(folder / "episodes.csv", algo, layout, seed, route_length=10.0) as rec:
        for k in range(episodes):
            goal = rng.random() < min(0.9, level / 4)
            steps = int(rng.integers(20, 40) if goal else 60)
            frames += steps
            rec.add_episode({"return": level + rng.normal(0, 0.5) + k / episodes, "steps": steps,
                             "collisions": int(rng.poisson(1.0)), "fell": 0, "reached_goal": int(goal),
                             "timed_out": int(not goal), "path_length": 12.0, "min_clearance": 0.3},
                            frames, epsilon=max(0.05, 1 - k / episodes), lr=1e-3,
                            entropy=1.2 - k / episodes if algo == "ppo" else None)
    final = {"episodes": 10, "success_rate": min(1.0, level / 4), "spl": 0.5, "return": level, "steps": 30.0,
             "median_steps_to_goal": 28.0, "collisions": 0.2, "fell": 0.1 * seed, "timed_out": 0.0}
    (folder / "summary.json").write_text(json.dumps({"algorithm": algo, "layout": layout, "seed": seed,
                                                     "frames": frames, "episodes": episodes,
                                                     "final_greedy_eval": final}))


@pytest.fixture
def fake_study(tmp_path):
    rng = np.random.default_rng(0)
    for layout in ("simple", "dynamic"):
        for algo, base in (("dqn", 1.0), ("ppo", 3.0)):
            for seed in range(3):
                fake_run(tmp_path / f"{algo}_{layout}_s{seed}", algo, layout, seed, base + rng.normal(0, 0.2), rng)
    (tmp_path / "q_simple_s0").mkdir()
    (tmp_path / "q_simple_s0" / "error.txt").write_text("Traceback ...\nRuntimeError: boom\n")
    (tmp_path / "q_simple_s1").mkdir()
    (tmp_path / "q_simple_s1" / "config.json").write_text(json.dumps({"algorithm": "q", "layout": "simple",
                                                                      "seed": 1}))
    return tmp_path


def test_analysis_figures_and_report_from_a_fake_study(fake_study):
    paths = write_report(fake_study)
    md = Path(paths["md"]).read_text()
    page = Path(paths["html"]).read_text()
    for section in ("## How it was produced", "## Runs", "## Summary", "## Results", "### Final greedy evaluation",
                    "### Interquartile mean", "## Statistical tests", "## Figures", "### dynamic"):
        assert section in md, section
    assert "1 failed" in md and "RuntimeError: boom" in md and "q_simple_s1" in md  # failed + unfinished listed
    assert "PPO's mean return per episode is higher (better) than DQN's" not in md  # DQN comes first (sorted)
    assert "DQN's mean return per episode is lower (worse) than PPO's" in md
    assert "cannot reach p < 0.05" in md  # 3 seeds: the rank-sum test is flagged as too small
    assert "- simple, mean return per episode: PPO leads" in md and "significantly ahead of DQN" in md
    figures = sorted(p.name for p in (fake_study / "figures").iterdir())
    for stem in ("fig4_reward", "fig5_schedules", "fig6_steps", "fig7_goal", "fig8_collisions"):
        for x in ("episodes", "frames"):
            assert f"{stem}_{x}.png" in figures and f"{stem}_{x}.svg" in figures
    assert {"fig9_reward_box.png", "fig10_steps_box.svg"} <= set(figures)
    assert md.count("![") == 12 and "figures/fig4_reward_episodes.png" in md
    assert page.startswith("<!DOCTYPE html>") and page.count("data:image/png;base64,") == 12
    assert page.count("<table>") == md.count("\n|---") == 4 and "<th>falls / episode</th>" in page
    assert "<ul>\n<li>On simple, DQN's mean return per episode is lower (worse) than PPO's" in page  # nested
    assert "difference 95% CI [" in md  # Welch's CI of the difference, from scipy
    analysis = st.analyse(fake_study, last=20, reps=200)
    assert analysis["algorithms"] == ["dqn", "ppo"] and analysis["layouts"] == ["dynamic", "simple"]
    assert {r["status"] for r in analysis["runs"]} == {"finished", "failed", "unfinished"}
    assert len(analysis["seed_rows"]) == 12 and analysis["seed_rows"][0]["window"] == "last 20 of 60 episodes"
    pair = analysis["tests"]["simple"]["return"]["pairs"][0]
    assert pair["a"] == "dqn" and pair["welch"]["p_holm"] < 0.05
    assert "success_rate" in analysis["pooled"]
    box = {(r["layout"], r["algorithm"]): r for r in analysis["episodes"]}
    assert box[("simple", "ppo")]["return"]["n"] == 3 * 20
    fell = {(r["layout"], r["algorithm"], r["seed"]): r["eval_fell"] for r in analysis["seed_rows"]}
    assert fell[("simple", "ppo", 2)] == pytest.approx(0.2)  # summary.json's "fell" reaches the seed table
    assert analysis["summary"]["simple"]["ppo"]["eval_fell"]["mean"] == pytest.approx(0.1)
    public = {k: v for k, v in analysis.items() if not k.startswith("_")}
    back = json.loads(json.dumps(to_jsonable(public), allow_nan=False))
    assert back["seed_rows"][0]["window"] == "last 20 of 60 episodes" and back["summary"]["simple"]["ppo"]["spl"]


def test_trailing_mean_and_median_match_a_plain_loop():
    x = np.random.default_rng(4).normal(size=300)
    x[::7], x[100:180] = np.nan, np.nan
    for window in (1, 5, 50):
        windows = [x[max(0, i - window + 1):i + 1] for i in range(len(x))]
        finite = [w[np.isfinite(w)] for w in windows]
        np.testing.assert_allclose(trailing_mean(x, window), [w.mean() if len(w) else np.nan for w in finite])
        np.testing.assert_allclose(rolling_median(x, window), [np.median(w) if len(w) else np.nan for w in finite])
    assert rolling_median(np.array([1.0, 9.0, 2.0, np.nan]), 3).tolist() == [1.0, 5.0, 2.0, 5.5]


def test_markdown_page_renders_the_report_subset_and_embeds_pngs(tmp_path):
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "a.png").write_bytes(b"\x89PNG fake")
    text = ("# T\n\npara `a<b` **bold**, p < 0.05\n\n- one\n    - two\n- three\n\n| x | y |\n|---|---|\n| 1 | 2 |\n"
            "\n```json\n{\"k\": 1}\n```\n\n![fig](figures/a.png)\n\n![gone](figures/missing.png)\n")
    page = markdown_to_html(text, base=tmp_path, title="a <title>")
    assert page.startswith("<!DOCTYPE html>") and "<title>a &lt;title&gt;</title>" in page
    assert "<h1>T</h1>" in page and "<code>a&lt;b</code>" in page and "<strong>bold</strong>" in page
    assert "p &lt; 0.05" in page
    assert page.count("<ul>") == 2 and page.index("<li>two</li>") < page.index("</ul>")  # nested in "one"
    assert "<table>" in page and "<th>x</th>" in page and "<td>2</td>" in page and "|---|" not in page
    assert "<pre><code" in page and "{&quot;k&quot;: 1}" in page
    assert "data:image/png;base64," + __import__("base64").b64encode(b"\x89PNG fake").decode() in page
    assert 'src="figures/missing.png"' in page  # a missing file stays a link


# ---------------------------------------------------------------------------------------------------- runner
TINY = ["num_envs=4", "time_limit=10", "eval_episodes=1", "media=false"]


def test_runner_end_to_end_skips_finished_runs_resumes_interrupted_ones_and_restarts_failed_ones(tmp_path):
    out = tmp_path / "study"
    cfg = StudyConfig(algorithms=["q"], layouts=["simple"], seeds=2, total_frames=64, workers=2, out=str(out),
                      overrides=[*TINY, "eval_every=32"], formats=["png"], bootstrap=100)
    first = run_study(cfg, log=lambda *_: None)
    assert sorted(first["runs"]["ran"]) == ["q_simple_s0", "q_simple_s1"] and not first["runs"]["failed"]
    summaries = {n: out / n / "summary.json" for n in ("q_simple_s0", "q_simple_s1")}
    mtimes = {n: p.stat().st_mtime_ns for n, p in summaries.items()}
    saved = json.loads((out / "study.json").read_text())
    assert saved["config"]["seeds"] == 2 and "total_frames=64" in saved["reproduce"]
    assert saved["runs"]["q_simple_s0"]["num_envs"] == 4
    assert (out / "report.md").exists() and (out / "report.html").exists() and (out / "statistics.json").exists()
    assert json.loads((out / "q_simple_s1" / "config.json").read_text())["seed"] == 1

    second = run_study(cfg, log=lambda *_: None)  # everything finished: nothing is trained again
    assert sorted(second["runs"]["skipped"]) == sorted(summaries) and not second["runs"]["ran"]
    assert {n: p.stat().st_mtime_ns for n, p in summaries.items()} == mtimes

    # s1 interrupted half-way (its config, its checkpoint and records at its evaluation at 32 frames, no
    # summary.json); plus a run that fails in its process
    shutil.copytree(out / "q_simple_s1", tmp_path / "whole_s1")
    shutil.rmtree(out / "q_simple_s1")
    runs = plan(cfg)
    train("q", apply_overrides(get_algorithm("q").default_config(), runs[1]["args"]), hooks=[StopAt(32)])
    summaries["q_simple_s1"].unlink()
    bad = {**runs[0], "name": "q_nowhere_s0", "dir": out / "q_nowhere_s0",
           "args": [*runs[0]["args"], "layout=no_such_layout", f"run_dir={out / 'q_nowhere_s0'}"]}
    third = run_study(cfg, log=lambda *_: None)
    assert third["runs"]["continued"] == ["q_simple_s1"] and third["runs"]["ran"] == ["q_simple_s1"]
    assert "resuming from the last checkpoint" in (out / "q_simple_s1" / "train.log").read_text()
    for name in ("episodes.csv", "evaluations.csv"):  # it went on from 32 frames as if never stopped
        assert timeless_rows(out / "q_simple_s1" / name) == timeless_rows(tmp_path / "whole_s1" / name), name
    assert_same_modules(out / "q_simple_s1", tmp_path / "whole_s1")
    assert summaries["q_simple_s0"].stat().st_mtime_ns == mtimes["q_simple_s0"]

    # a failed run starts again from nothing, as does one saved with another config; neither is resumed
    outcome = execute([*plan(cfg), bad], workers=2, log=lambda *_: None)
    assert outcome["failed"] == ["q_nowhere_s0"] and "Traceback" in (out / "q_nowhere_s0" / "error.txt").read_text()
    (out / "q_simple_s1" / "summary.json").unlink()
    (out / "q_simple_s1" / "stale.txt").write_text("left by a killed run")
    saved = json.loads((out / "q_simple_s1" / "config.json").read_text())
    (out / "q_simple_s1" / "config.json").write_text(json.dumps({**saved, "gamma": 0.5}))
    again = [*plan(cfg), bad]
    mark_resumable(again, log=lambda *_: None)
    assert not again[1]["resume"] and not again[2]["resume"]  # another config; error.txt
    outcome = execute(again, workers=2, log=lambda *_: None)
    assert outcome["restarted"] == ["q_simple_s1", "q_nowhere_s0"] and outcome["ran"] == ["q_simple_s1"]
    assert not (out / "q_simple_s1" / "stale.txt").exists() and summaries["q_simple_s1"].exists()

    with pytest.raises(StudyError, match="another config"):  # a finished run is never silently reused
        run_study(StudyConfig(**{**cfg.__dict__, "total_frames": 128}), log=lambda *_: None)


def test_bad_grids_fail_fast(tmp_path):
    out = tmp_path / "never"
    with pytest.raises(StudyError, match="unknown algorithm.*'dqnn'.*registered: .*dqn"):
        run_study(StudyConfig(algorithms=["q", "dqnn"], out=str(out)), log=lambda *_: None)
    with pytest.raises(StudyError, match="unknown config key 'num_env'"):
        run_study(StudyConfig(algorithms=["q"], overrides=["num_env=4"], out=str(out)), log=lambda *_: None)
    with pytest.raises(StudyError, match="name no registered algorithm"):
        run_study(StudyConfig(algorithms=["q"], overrides=["pppo.epochs=4"], out=str(out)), log=lambda *_: None)
    assert not out.exists()


def test_scoped_overrides_and_list_values():
    cfg = StudyConfig(algorithms=["q", "dqn"], layouts=["simple"], seeds=1,
                      overrides=["num_envs=8", "dqn.hidden=[64", "64]", "q.alpha=0.5"])
    runs = {r["algorithm"]: r["config"] for r in plan(cfg)}
    assert runs["dqn"]["hidden"] == [64, 64] and runs["dqn"]["num_envs"] == 8 and runs["q"]["alpha"] == 0.5
    budget = plan(StudyConfig(algorithms=["q"], layouts=["simple", "dynamic"], seeds=2, episodes=7, out="runs/x"))
    assert [r["name"] for r in budget] == ["q_simple_s0", "q_simple_s1", "q_dynamic_s0", "q_dynamic_s1"]
    assert all(r["config"]["max_episodes"] == 7 and r["config"]["progress"] is False for r in budget)
    assert budget[0]["config"]["total_frames"] == get_algorithm("q").default_config().total_frames  # 0: its own
    assert budget[3]["config"]["seed"] == 1 and budget[3]["config"]["run_dir"] == str(Path("runs/x/q_dynamic_s1"))


def test_recipe_imports_without_side_effects_and_parses_keys(capsys):
    module = load_recipe("compare")
    assert isinstance(module.defaults, StudyConfig) and capsys.readouterr().out == ""
    cfg = parse_cli(module.defaults, ["algorithms=[q,dqn,ppo]", "layouts=[simple]", "seeds=3", "total_frames=50000",
                                      "workers=2", "out=runs/x", "overrides=[num_envs=16,ppo.epochs=4]"])
    assert cfg.algorithms == ["q", "dqn", "ppo"] and cfg.layouts == ["simple"] and cfg.seeds == 3
    assert cfg.overrides == ["num_envs=16", "ppo.epochs=4"]
    with pytest.raises(SystemExit):
        parse_cli(module.defaults, ["--help"])
    assert "algorithms" in capsys.readouterr().out


def test_a_finished_run_lacking_a_key_added_since_is_kept_only_at_that_keys_default(tmp_path):
    from guidedog.analysis.study import StudyConfig, StudyError, check_finished, plan

    def runs_with(saved_edit, overrides=()):
        runs = plan(StudyConfig(algorithms=["q"], layouts=["simple"], seeds=1, out=str(tmp_path),
                                overrides=list(overrides)))
        saved = json.loads(json.dumps(runs[0]["config"]))
        saved_edit(saved)
        runs[0]["dir"].mkdir(parents=True, exist_ok=True)
        (runs[0]["dir"] / "config.json").write_text(json.dumps(saved))
        (runs[0]["dir"] / "summary.json").write_text("{}")
        return runs

    check_finished(runs_with(lambda c: c.pop("pedestrian_avoidance")))  # added since, asked for at its default
    with pytest.raises(StudyError, match="pedestrian_avoidance: None -> 'sidestep'"):
        check_finished(runs_with(lambda c: c.pop("pedestrian_avoidance"), ["pedestrian_avoidance=sidestep"]))
    with pytest.raises(StudyError, match="gamma: 0.5 -> 0.99"):
        check_finished(runs_with(lambda c: c.update(gamma=0.5)))
    # a key whose default changed what runs do: a run saved before it did its legacy value, not today's default
    check_finished(runs_with(lambda c: c.pop("eval_body"), ["eval_body=same"]))
    with pytest.raises(StudyError, match="eval_body: None -> 'quadruped'"):
        check_finished(runs_with(lambda c: c.pop("eval_body")))
