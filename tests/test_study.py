"""The comparison study: statistics on synthetic data, figures and report from a fake study folder, the runner end
to end on a tiny budget (resume, restart, failure isolation, fail-fast errors)."""

import importlib.util
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from guidedog.analysis import statistics as st
from guidedog.analysis.report import markdown_to_html, write_report
from guidedog.analysis.study import StudyConfig, StudyError, execute, plan, run_study
from guidedog.logging.records import EpisodeRecorder
from guidedog.config import parse_cli

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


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


def test_run_metrics_use_the_last_episodes_window():
    rec = {"episode": np.arange(1, 11), "frames": np.arange(1, 11) * 10.0, "return": np.r_[np.zeros(5), np.ones(5)],
           "steps": np.full(10, 7.0), "reached_goal": np.r_[np.zeros(5), np.ones(5)], "spl": np.full(10, 0.5),
           "collisions": np.zeros(10), "fell": np.zeros(10)}
    run = {"algorithm": "q", "layout": "simple", "seed": 0, "records": rec, "summary": None}
    last = st.run_metrics(run, last=5)
    assert last["return"] == 1.0 and last["success_rate"] == 1.0 and last["window"] == "last 5 of 10 episodes"
    whole = st.run_metrics(run, last=0)
    assert whole["return"] == 0.5 and whole["window"] == "all 10 episodes" and math.isnan(whole["eval_success_rate"])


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
             "median_steps_to_goal": 28.0, "collisions": 0.2, "falls": 0.0}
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
    t0 = time.time()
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
    assert page.startswith("<!DOCTYPE html>") and "<table>" in page and page.count("data:image/png;base64,") == 12
    analysis = st.analyse(fake_study, last=20, reps=200)
    assert analysis["algorithms"] == ["dqn", "ppo"] and analysis["layouts"] == ["dynamic", "simple"]
    assert {r["status"] for r in analysis["runs"]} == {"finished", "failed", "unfinished"}
    assert len(analysis["seed_rows"]) == 12 and analysis["seed_rows"][0]["window"] == "last 20 of 60 episodes"
    pair = analysis["tests"]["simple"]["return"]["pairs"][0]
    assert pair["a"] == "dqn" and pair["welch"]["p_holm"] < 0.05
    assert "success_rate" in analysis["pooled"]
    box = {(r["layout"], r["algorithm"]): r for r in analysis["episodes"]}
    assert box[("simple", "ppo")]["return"]["n"] == 3 * 20
    json.dumps(st.to_jsonable(analysis), allow_nan=False)
    assert time.time() - t0 < 40


def test_vectorised_smoothing_matches_plots_smooth():
    from guidedog.analysis.figures import rolling_median, trailing_mean
    from guidedog.training.plots import smooth

    x = np.random.default_rng(4).normal(size=500)
    x[::7], x[100:180] = np.nan, np.nan
    for window in (1, 5, 50):
        np.testing.assert_allclose(trailing_mean(x, window), smooth(x, window), equal_nan=True)
    assert rolling_median(np.array([1.0, 9.0, 2.0, np.nan]), 3).tolist() == [1.0, 5.0, 2.0, 5.5]


def test_markdown_converter_handles_the_report_subset(tmp_path):
    page = markdown_to_html("# T\n\npara `a<b` **bold**\n\n- one\n  - two\n- three\n\n| x | y |\n|---|---|\n| 1 | 2 |\n"
                            "\n```json\n{\"k\": 1}\n```\n", base=tmp_path)
    assert "<h1>T</h1>" in page and "<code>a&lt;b</code>" in page and "<strong>bold</strong>" in page
    assert page.count("<ul>") == 2 and page.count("</ul>") == 2 and "<td>2</td>" in page
    assert "{&quot;k&quot;: 1}" in page or '{"k": 1}' in page


# ---------------------------------------------------------------------------------------------------- runner
TINY = ["num_envs=4", "time_limit=10", "eval_episodes=1", "media=false"]


def test_runner_end_to_end_resumes_and_restarts(tmp_path):
    out = tmp_path / "study"
    cfg = StudyConfig(algorithms=["q"], layouts=["simple"], seeds=2, total_frames=64, workers=2, out=str(out),
                      overrides=TINY, formats=["png"], bootstrap=100)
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

    # s1 interrupted (no summary.json, a stale file left behind); plus a run that fails in its process
    summaries["q_simple_s1"].unlink()
    (out / "q_simple_s1" / "stale.txt").write_text("left by a killed run")
    runs = plan(cfg)
    bad = {**runs[0], "name": "q_nowhere_s0", "dir": out / "q_nowhere_s0",
           "args": [*runs[0]["args"], "layout=no_such_layout", f"run_dir={out / 'q_nowhere_s0'}"]}
    outcome = execute([*runs, bad], workers=2, log=lambda *_: None)
    assert outcome["skipped"] == ["q_simple_s0"] and outcome["restarted"] == ["q_simple_s1"]
    assert outcome["ran"] == ["q_simple_s1"] and outcome["failed"] == ["q_nowhere_s0"]
    assert summaries["q_simple_s1"].exists() and not (out / "q_simple_s1" / "stale.txt").exists()
    assert summaries["q_simple_s0"].stat().st_mtime_ns == mtimes["q_simple_s0"]
    assert "Traceback" in (out / "q_nowhere_s0" / "error.txt").read_text()

    with pytest.raises(StudyError, match="another config"):  # a finished run is never silently reused
        run_study(StudyConfig(**{**cfg.__dict__, "total_frames": 128}), log=lambda *_: None)


def test_bad_grids_fail_fast(tmp_path):
    out = tmp_path / "never"
    t0 = time.time()
    with pytest.raises(StudyError, match="unknown algorithm.*'dqnn'.*registered: .*dqn"):
        run_study(StudyConfig(algorithms=["q", "dqnn"], out=str(out)), log=lambda *_: None)
    with pytest.raises(StudyError, match="unknown config key 'num_env'"):
        run_study(StudyConfig(algorithms=["q"], overrides=["num_env=4"], out=str(out)), log=lambda *_: None)
    with pytest.raises(StudyError, match="name no registered algorithm"):
        run_study(StudyConfig(algorithms=["q"], overrides=["pppo.epochs=4"], out=str(out)), log=lambda *_: None)
    assert not out.exists() and time.time() - t0 < 10


def test_scoped_overrides_and_list_values():
    cfg = StudyConfig(algorithms=["q", "dqn"], layouts=["simple"], seeds=1,
                      overrides=["num_envs=8", "dqn.hidden=[64", "64]", "q.alpha=0.5"])
    runs = {r["algorithm"]: r["config"] for r in plan(cfg)}
    assert runs["dqn"]["hidden"] == [64, 64] and runs["dqn"]["num_envs"] == 8 and runs["q"]["alpha"] == 0.5
    budget = plan(StudyConfig(algorithms=["q"], layouts=["simple", "dynamic"], seeds=2, episodes=7, out="runs/x"))
    assert [r["name"] for r in budget] == ["q_simple_s0", "q_simple_s1", "q_dynamic_s0", "q_dynamic_s1"]
    assert all(r["config"]["max_episodes"] == 7 and r["config"]["progress"] is False for r in budget)
    from guidedog.algorithms import get_algorithm

    assert budget[0]["config"]["total_frames"] == get_algorithm("q").default_config().total_frames  # 0: its own
    assert budget[3]["config"]["seed"] == 1 and budget[3]["config"]["run_dir"] == str(Path("runs/x/q_dynamic_s1"))


def test_recipe_imports_without_side_effects_and_parses_keys(capsys):
    spec = importlib.util.spec_from_file_location("compare", RECIPES / "compare.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert isinstance(module.defaults, StudyConfig) and capsys.readouterr().out == ""
    cfg = parse_cli(module.defaults, ["algorithms=[q,dqn,ppo]", "layouts=[simple]", "seeds=3", "total_frames=50000",
                                      "workers=2", "out=runs/x", "overrides=[num_envs=16,ppo.epochs=4]"])
    assert cfg.algorithms == ["q", "dqn", "ppo"] and cfg.layouts == ["simple"] and cfg.seeds == 3
    assert cfg.overrides == ["num_envs=16", "ppo.epochs=4"]
    with pytest.raises(SystemExit):
        parse_cli(module.defaults, ["--help"])
    assert "algorithms" in capsys.readouterr().out
