"""The study report: ``report.md`` and a self-contained ``report.html`` in the study folder.

What it holds: how the study was produced (the exact command, the study config, each algorithm's run config),
which runs finished, the results table (mean ± 95% CI across seeds; the final greedy evaluation), IQMs with
bootstrap CIs, the tests in plain words, and the figures. The HTML is the Markdown rendered by the ``markdown``
package (tables and fenced code extensions), with the PNGs embedded as data URIs so the one file can be mailed.
"""

from __future__ import annotations

import base64
import html
import json
import math
import time
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import markdown
from markdown.extensions import Extension
from markdown.treeprocessors import Treeprocessor

from guidedog.analysis.figures import make_figures
from guidedog.analysis.statistics import ALPHA, METRICS, analyse

NAMES = {"q": "Q-learning", "dqn": "DQN", "ppo": "PPO", "hybrid_q": "hybrid Q-learning"}


def display(algorithm: str) -> str:
    return NAMES.get(algorithm, algorithm)


def fmt(x: Any, digits: int = 3) -> str:
    """A number with ``digits`` significant digits; NaN / None as an en dash."""
    if x is None:
        return "–"
    x = float(x)
    if not math.isfinite(x):
        return "–"
    if x == 0:
        return "0"
    if abs(x) >= 10 ** digits:
        return f"{x:.0f}"
    return f"{x:.{digits}g}"


def fmt_p(p: float, name: str = "p") -> str:
    """"p = 0.012" / "p < 0.001" (``name`` e.g. "Holm-adjusted p")."""
    if not math.isfinite(p):
        return f"{name} undefined"
    return f"{name} < 0.001" if p < 0.001 else f"{name} = {p:.3f}"


def mean_ci(cell: Mapping[str, float], percent: bool = False) -> str:
    """"mean ± half-width (n)" of a :func:`~guidedog.analysis.statistics.describe` cell."""
    if not cell or cell.get("n", 0) == 0:
        return "–"
    scale = 100.0 if percent else 1.0
    mean = cell["mean"] * scale
    unit = "%" if percent else ""
    if math.isfinite(cell["ci_high"]):
        return f"{fmt(mean)}{unit} ± {fmt((cell['ci_high'] - cell['mean']) * scale, 2)}"
    return f"{fmt(mean)}{unit}"


def iqm_cell(cell: Mapping[str, float], percent: bool = False) -> str:
    if not cell or not math.isfinite(cell.get("iqm", math.nan)):
        return "–"
    s = 100.0 if percent else 1.0
    ci = (f" [{fmt(cell['ci_low'] * s)}, {fmt(cell['ci_high'] * s)}]"
          if math.isfinite(cell.get("ci_low", math.nan)) else "")
    unit = "%" if percent else ""
    return f"{fmt(cell['iqm'] * s)}{unit}{ci}"


# ---------------------------------------------------------------------------------------------------- sections
def _header(out: Path, analysis, study) -> list[str]:
    algos = ", ".join(display(a) for a in analysis["algorithms"]) or "no algorithms"
    lines = [f"# Comparison study: {algos} on {', '.join(analysis['layouts']) or 'no layouts'}", "",
             f"Study folder `{out}`, report written {time.strftime('%Y-%m-%d %H:%M:%S')}.", ""]
    lines += ["## How it was produced", ""]
    if study is None:
        lines += ["No study.json in the folder: the runs were found in it, not launched by the study runner.", ""]
        return lines
    lines += [f"- Command: `{study.get('command', '?')}`",
              f"- Equivalent recipe command: `{study.get('reproduce', '?')}`",
              f"- Started {study.get('started', '?')}, Python {study.get('python', '?')}", "",
              "Study config (study.json):", "", "```json", json.dumps(study.get("config", {}), indent=2), "```", ""]
    per_algo: dict[str, dict] = {}
    for config in (study.get("runs") or {}).values():
        per_algo.setdefault(config.get("algorithm", "?"), config)
    if per_algo:
        lines += ["Run config of each algorithm (the first run of the grid; the others differ only in `layout`, "
                  "`seed` and `run_dir`; every run folder holds its own config.json):", ""]
        for algo, config in per_algo.items():
            shown = {k: v for k, v in config.items() if k not in ("layout", "seed", "run_dir")}
            lines += [f"`{algo}`:", "", "```json", json.dumps(shown, indent=1, sort_keys=True), "```", ""]
    return lines


def _runs(analysis, study) -> list[str]:
    runs = analysis["runs"]
    by = {s: [r for r in runs if r["status"] == s] for s in ("finished", "failed", "unfinished")}
    lines = ["## Runs", "", f"{len(by['finished'])} finished, {len(by['failed'])} failed, "
             f"{len(by['unfinished'])} unfinished run folder(s)."]
    planned = set((study or {}).get("runs") or {})
    missing = sorted(planned - {r["name"] for r in runs})
    if missing:
        lines.append(f"Planned but absent: {', '.join(missing)}.")
    lines.append("")
    for r in by["failed"]:
        lines.append(f"- `{r['name']}` failed: {r['error']} (see `{r['name']}/error.txt`)")
    for r in by["unfinished"]:
        lines.append(f"- `{r['name']}` has no summary.json (interrupted or still running); left out of the results")
    if by["failed"] or by["unfinished"]:
        lines.append("")
    rows = analysis["seed_rows"]
    budget = int(((study or {}).get("config") or {}).get("episodes", 0) or 0)
    short = [r for r in rows if budget > 0 and r["episodes"] < budget]
    if short:
        names = ", ".join(f"{r['algorithm']}_{r['layout']}_s{r['seed']} ({r['episodes']})" for r in short)
        lines += [f"{len(short)} run(s) stopped at the frame cap (total_frames) before the episode budget of "
                  f"{budget}: {names}.", ""]
    if rows:
        windows = sorted({r["window"] for r in rows})
        last = analysis["last"]
        what = f"the last {last} episodes of each run" if last > 0 else "every episode of each run"
        lines += [f"Training metrics are computed per run over {what} (runs shorter than that: all their "
                  f"episodes; here: {'; '.join(windows[:4])}{' ...' if len(windows) > 4 else ''}), so each run "
                  "(seed) contributes one number; episodes of one run are not independent samples.", ""]
    return lines


def _headline(analysis) -> list[str]:
    """Per layout: who leads on greedy success and on return, and which of those leads the tests support."""
    lines = ["## Summary", ""]
    for layout in analysis["layouts"]:
        for metric in ("eval_success_rate", "return"):
            test = analysis["tests"].get(layout, {}).get(metric)
            cells = {a: c[metric] for a, c in analysis["summary"].get(layout, {}).items() if c[metric]["n"]}
            if not test or len(cells) < 2:
                continue
            higher = METRICS[metric][1]
            best = (max if higher else min)(cells, key=lambda a: cells[a]["mean"])
            pct = metric.endswith("success_rate")
            if len({c["mean"] for c in cells.values()}) == 1:
                lines.append(f"- {layout}, {METRICS[metric][0]}: all algorithms equal "
                             f"({mean_ci(cells[best], pct)}).")
                continue
            beaten, tied = [], []
            for p in test["pairs"]:
                if best not in (p["a"], p["b"]):
                    continue
                other = p["b"] if p["a"] == best else p["a"]
                significant = math.isfinite(p["welch"]["p_holm"]) and p["welch"]["p_holm"] < ALPHA
                (beaten if significant else tied).append(display(other))
            text = (f"- {layout}, {METRICS[metric][0]}: {display(best)} leads ({mean_ci(cells[best], pct)} across "
                    f"{cells[best]['n']} seeds)")
            if beaten:
                text += f"; significantly ahead of {', '.join(beaten)}"
            if tied:
                text += f"; not distinguishable from {', '.join(tied)} at this number of seeds"
            lines.append(text + ".")
    return [*lines, ""] if len(lines) > 2 else []


def _tables(analysis) -> list[str]:
    summ = analysis["summary"]
    lines = ["## Results", "",
             "Mean ± 95% CI half-width across seeds (t-interval; no interval with one seed).", "",
             "### Training (the window of each run)", "",
             "| layout | algorithm | seeds | frames / run | episodes / run | success | SPL | steps / episode | "
             "steps to goal | collisions / episode | falls / episode | return / episode |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    rows = analysis["seed_rows"]
    for layout in analysis["layouts"]:
        for algo in analysis["algorithms"]:
            cell = summ.get(layout, {}).get(algo)
            if not cell or cell["return"]["n"] == 0:
                continue
            mine = [r for r in rows if r["layout"] == layout and r["algorithm"] == algo]
            frames = sum(r["frames"] for r in mine) / len(mine)
            episodes = sum(r["episodes"] for r in mine) / len(mine)
            lines.append(f"| {layout} | {display(algo)} | {cell['return']['n']} | {fmt(frames)} | {fmt(episodes)}"
                         f" | {mean_ci(cell['success_rate'], True)} | {mean_ci(cell['spl'])} | "
                         f"{mean_ci(cell['steps'])} | {mean_ci(cell['steps_to_goal'])} | "
                         f"{mean_ci(cell['collisions'])} | {mean_ci(cell['fell'])} | {mean_ci(cell['return'])} |")
    lines += ["", "### Final greedy evaluation (from the fixed start, summary.json)", "",
              "| layout | algorithm | seeds | episodes / eval | success | SPL | median steps to goal | steps / episode "
              "| collisions / episode | falls / episode | return / episode |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for layout in analysis["layouts"]:
        for algo in analysis["algorithms"]:
            cell = summ.get(layout, {}).get(algo)
            if not cell or cell["eval_success_rate"]["n"] == 0:
                continue
            evals = [r["eval_episodes"] for r in rows if r["layout"] == layout and r["algorithm"] == algo]
            lines.append(f"| {layout} | {display(algo)} | {cell['eval_success_rate']['n']} | "
                         f"{fmt(sum(evals) / max(len(evals), 1))} | {mean_ci(cell['eval_success_rate'], True)} | "
                         f"{mean_ci(cell['eval_spl'])} | {mean_ci(cell['eval_median_steps_to_goal'])} | "
                         f"{mean_ci(cell['eval_steps'])} | {mean_ci(cell['eval_collisions'])} | "
                         f"{mean_ci(cell['eval_fell'])} | {mean_ci(cell['eval_return'])} |")
    lines += _handler_table(analysis)
    lines += ["", "### Interquartile mean across seeds [stratified bootstrap 95% CI]", "",
              f"IQM = mean of the middle 50% of the runs (robust to one lucky or broken seed); percentile bootstrap "
              f"with {analysis['reps']} resamples of the runs (rliable's method).", "",
              "| layout | algorithm | return / episode | success | SPL | greedy success | greedy return |",
              "|---|---|---|---|---|---|---|"]
    for layout in analysis["layouts"]:
        for algo in analysis["algorithms"]:
            c = summ.get(layout, {}).get(algo)
            if not c or c["return"]["n"] == 0:
                continue
            iq = {m: {"iqm": c[m]["iqm_iqm"], "ci_low": c[m]["iqm_ci_low"], "ci_high": c[m]["iqm_ci_high"]}
                  for m in ("return", "success_rate", "spl", "eval_success_rate", "eval_return")}
            lines.append(f"| {layout} | {display(algo)} | {iqm_cell(iq['return'])} | "
                         f"{iqm_cell(iq['success_rate'], True)} | {iqm_cell(iq['spl'])} | "
                         f"{iqm_cell(iq['eval_success_rate'], True)} | {iqm_cell(iq['eval_return'])} |")
    pooled = analysis.get("pooled") or {}
    if pooled:
        lines += ["", "Pooled over layouts (runs resampled within each layout): ", ""]
        for metric in ("success_rate", "spl", "eval_success_rate"):
            if metric not in pooled:
                continue
            pct = metric.endswith("success_rate")
            cells = [f"{display(a)} {iqm_cell(v, pct)}" for a, v in pooled[metric]["iqm"].items()]
            lines.append(f"- IQM {METRICS[metric][0]}: " + "; ".join(cells))
        lines.append("")
    lines.append("")
    return lines


def _handler_table(analysis) -> list[str]:
    """The team's numbers (issue 16), only where some run walked with the handler."""
    summ, rows = analysis["summary"], analysis["seed_rows"]
    if not any(math.isfinite(r.get("eval_team_success_rate", math.nan)) for r in rows):
        return []
    lines = ["", "### The handler: team success (final greedy evaluation)", "",
             "Team success: the dog reached the goal, the handler was within the harness length + 0.3 m of it then, "
             "and it never collided ([docs/handler.md](docs/handler.md)).", "",
             "| layout | algorithm | seeds | success | collision-free success | team success | handler collisions / "
             "episode | near misses / episode | handler min clearance (m) | handler heading change (rad/m) | peak "
             "tension (m) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for layout in analysis["layouts"]:
        for algo in analysis["algorithms"]:
            cell = summ.get(layout, {}).get(algo)
            if not cell or cell["eval_team_success_rate"]["n"] == 0:
                continue
            lines.append(f"| {layout} | {display(algo)} | {cell['eval_team_success_rate']['n']} | "
                         f"{mean_ci(cell['eval_success_rate'], True)} | "
                         f"{mean_ci(cell['eval_collision_free_success_rate'], True)} | "
                         f"{mean_ci(cell['eval_team_success_rate'], True)} | "
                         f"{mean_ci(cell['eval_handler_collisions'])} | {mean_ci(cell['eval_near_misses'])} | "
                         f"{mean_ci(cell['eval_handler_min_clearance'])} | "
                         f"{mean_ci(cell['eval_handler_smoothness'])} | {mean_ci(cell['eval_peak_tension'])} |")
    return lines


def _difference(w: Mapping[str, Any], show) -> str:
    """The Welch 95% CI of mean(a) - mean(b) (not Holm-adjusted: an interval for this one pair)."""
    if not math.isfinite(w.get("ci_low", math.nan)):
        return "CI undefined"
    return f"95% CI [{show(w['ci_low'])}, {show(w['ci_high'])}]"


def _pair_sentence(layout: str, metric: str, pair: Mapping[str, Any], higher_is_better: bool) -> str:
    label = METRICS[metric][0]
    a, b = display(pair["a"]), display(pair["b"])
    w, u, poi = pair["welch"], pair["mann_whitney"], pair["poi"]
    show = (lambda v: f"{fmt(100 * v)}%") if metric.endswith("success_rate") else fmt
    means = f"{show(pair['mean_a'])} vs {show(pair['mean_b'])}, n = {pair['n_a']} and {pair['n_b']} seeds"
    if not math.isfinite(w["p_holm"]) and w["note"].startswith("the same value"):
        return f"On {layout}, {a}'s and {b}'s {label} are identical in every seed ({means}): nothing to test."
    elif not math.isfinite(w["p_holm"]):
        head = f"On {layout}, {a}'s and {b}'s {label} cannot be compared by a t-test ({means}): {w['note']}."
    elif w["p_holm"] < ALPHA:
        higher = pair["diff"] > 0
        better = "better" if higher == higher_is_better else "worse"
        head = (f"On {layout}, {a}'s {label} is {'higher' if higher else 'lower'} ({better}) than {b}'s ({means}; "
                f"difference {_difference(w, show)}; Welch t = {w['t']:.2f}, df = {w['df']:.1f}, "
                f"{fmt_p(w['p_holm'], 'Holm-adjusted p')}).")
    else:
        head = (f"On {layout}, {a}'s and {b}'s {label} do not differ significantly ({means}; difference "
                f"{_difference(w, show)}; Welch t = {w['t']:.2f}, df = {w['df']:.1f}, "
                f"{fmt_p(w['p_holm'], 'Holm-adjusted p')}).")
    if w["note"] and math.isfinite(w["p_holm"]):
        head += f" Note: {w['note']}."
    tail = []
    if math.isfinite(u["p_holm"]):
        tail.append(f"Mann-Whitney U = {fmt(u['u'])}, {fmt_p(u['p_holm'], 'Holm-adjusted p')}"
                    + (f" ({u['note']})" if u["note"] else ""))
    elif u["note"]:
        tail.append(f"Mann-Whitney: {u['note']}")
    if math.isfinite(poi["p"]):
        ci = f" [{poi['ci_low']:.2f}, {poi['ci_high']:.2f}]" if math.isfinite(poi["ci_low"]) else ""
        tail.append(f"probability that a {a} run beats a {b} run: {poi['p']:.2f}{ci}")
    return head + (" " + "; ".join(tail) + "." if tail else "")


def _tests(analysis) -> list[str]:
    lines = ["## Statistical tests", "",
             f"One number per run (seed). A difference is called significant when Welch's t-test, Holm-adjusted "
             f"over the pairs of algorithms of one layout and metric, gives p < {ALPHA}; the Mann-Whitney U "
             "(Wilcoxon rank-sum) test is the distribution-free check, and the probability of improvement "
             "(P(X beats Y), ties half; 0.5 = no difference) comes with a stratified bootstrap 95% CI. With "
             "fewer than 4 seeds per algorithm the rank-sum test cannot reach p < 0.05 at all.", ""]
    for layout in analysis["layouts"]:
        lines += [f"### {layout}", ""]
        for metric, test in analysis["tests"].get(layout, {}).items():
            om = test["omnibus"]
            label = METRICS[metric][0]
            if om["k"] < 2:
                lines += [f"- **{label}**: {om['note'] or 'fewer than two algorithms'}.", ""]
                continue
            parts = []
            if math.isfinite(om["welch_p"]):
                name = "Welch's t-test" if om["k"] == 2 else "Welch's ANOVA"
                stat = f"t² = F = {om['welch_f']:.2f}" if om["k"] == 2 else f"F = {om['welch_f']:.2f}"
                parts.append(f"{name} {stat}, {fmt_p(om['welch_p'])}")
            elif om["note"]:
                parts.append(om["note"])
            if math.isfinite(om["kruskal_p"]):
                parts.append(f"Kruskal-Wallis H = {om['kruskal_h']:.2f}, {fmt_p(om['kruskal_p'])}")
            lines.append(f"- **{label}** across {om['k']} algorithms: " + "; ".join(parts) + ".")
            for pair in test["pairs"]:
                lines.append(f"    - {_pair_sentence(layout, metric, pair, test['higher_is_better'])}")
            lines.append("")
    pooled = analysis.get("pooled") or {}
    if pooled:
        lines += ["### Pooled over layouts (probability of improvement, stratified bootstrap)", ""]
        for metric, entry in pooled.items():
            for p in entry["poi"]:
                if math.isfinite(p["p"]):
                    lines.append(f"- {METRICS[metric][0]}: P({display(p['a'])} beats {display(p['b'])}) = "
                                 f"{p['p']:.2f} [{p['ci_low']:.2f}, {p['ci_high']:.2f}]")
        lines.append("")
    return lines


def _episode_table(analysis) -> list[str]:
    rows = analysis["episodes"]
    if not rows:
        return []
    lines = ["### Episode-level distribution (descriptive, the data of the box plots)", "",
             "Every episode of each run's window pooled over seeds: these are not independent samples, so no test "
             "is run on them.", "",
             "| layout | algorithm | episodes | return: median [Q1, Q3] | return: mean | steps: median [Q1, Q3] | "
             "steps: mean |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        ret, st = r["return"], r["steps"]
        if not ret.get("n"):
            continue
        lines.append(f"| {r['layout']} | {display(r['algorithm'])} | {ret['n']} | {fmt(ret['median'])} "
                     f"[{fmt(ret['q1'])}, {fmt(ret['q3'])}] | {fmt(ret['mean'])} | "
                     f"{fmt(st.get('median'))} [{fmt(st.get('q1'))}, {fmt(st.get('q3'))}] | {fmt(st.get('mean'))} |")
    return [*lines, ""]


def _figures(out: Path, figures: Sequence[Mapping[str, Any]]) -> list[str]:
    if not figures:
        return ["## Figures", "", "No figures (no finished runs).", ""]
    lines = ["## Figures", ""]
    for f in figures:
        files = f["files"]
        main = files.get("png") or next(iter(files.values()))
        rel = Path(main).relative_to(out) if Path(main).is_relative_to(out) else Path(main)
        others = " · ".join(f"[{fmt_}]({Path(p).relative_to(out) if Path(p).is_relative_to(out) else p})"
                            for fmt_, p in files.items())
        lines += [f"### {f['title']}", "", f"![{f['title']}]({rel.as_posix()})", "", f"{f['caption']} ({others})", ""]
    return lines


def build_markdown(out: str | Path, analysis: Mapping[str, Any], figures: Sequence[Mapping[str, Any]],
                   study: Mapping[str, Any] | None) -> str:
    out = Path(out)
    lines = [*_header(out, analysis, study), *_runs(analysis, study), *_headline(analysis), *_tables(analysis),
             *_episode_table(analysis), *_tests(analysis), *_figures(out, figures)]
    return "\n".join(lines).rstrip() + "\n"


def write_report(out: str | Path, analysis: Mapping[str, Any] | None = None,
                 figures: Sequence[Mapping[str, Any]] | None = None) -> dict[str, str]:
    """Write ``<out>/report.md`` and ``<out>/report.html``; the analysis and figures are built from the folder
    (with study.json's settings) when not given. Returns ``{"md": path, "html": path}``."""
    out = Path(out)
    study = _read_study(out)
    settings = (study or {}).get("config", {})
    if analysis is None:
        analysis = analyse(out, last=settings.get("last_episodes", 100), reps=settings.get("bootstrap", 2000),
                           algorithms=settings.get("algorithms"))
    if figures is None:
        figures = make_figures(out, analysis, window=settings.get("window", 50),
                               formats=settings.get("formats", ("png", "svg")))
    text = build_markdown(out, analysis, figures, study)
    md, page = out / "report.md", out / "report.html"
    md.write_text(text)
    page.write_text(markdown_to_html(text, base=out, title=text.splitlines()[0].lstrip("# ")))
    return {"md": str(md), "html": str(page)}


def _read_study(out: Path) -> dict | None:
    try:
        return json.loads((out / "study.json").read_text())
    except (OSError, ValueError):
        return None


# ---------------------------------------------------------------------------------------------------- HTML
_CSS = """body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;line-height:1.45;
color:#222}table{border-collapse:collapse;margin:1em 0;font-size:0.9em}th,td{border:1px solid #ccc;padding:3px 7px}
th{background:#f3f3f3}pre{background:#f6f6f6;padding:0.7em;overflow-x:auto;font-size:0.85em}code{background:#f6f6f6}
img{max-width:100%}h1,h2,h3{line-height:1.2}"""


class _EmbedPNGs(Treeprocessor):
    """Rewrites ``<img src="figures/x.png">`` to a data URI of the file under ``base`` (a one-file report)."""

    def __init__(self, md, base: Path | None):
        super().__init__(md)
        self.base = base

    def run(self, root: ET.Element) -> None:
        for img in root.iter("img"):
            src = img.get("src", "")
            if ":" in src:  # already a URL or a data URI
                continue
            path = self.base / src if self.base is not None else Path(src)
            if path.suffix.lower() == ".png" and path.is_file():
                img.set("src", "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii"))


class _EmbedPNGsExtension(Extension):
    def __init__(self, base: Path | None):
        super().__init__()
        self.base = base

    def extendMarkdown(self, md) -> None:  # noqa: N802 - the markdown package's hook name
        md.treeprocessors.register(_EmbedPNGs(md, self.base), "embed_pngs", 0)  # after inline images exist


def markdown_to_html(text: str, base: str | Path | None = None, title: str = "report") -> str:
    """Markdown (as this module writes it: tables, fenced code, 4-space nested lists) as one HTML page through the
    ``markdown`` package; PNG images under ``base`` are embedded as data URIs."""
    base = Path(base) if base is not None else None
    body = markdown.markdown(text, extensions=["tables", "fenced_code", "sane_lists", _EmbedPNGsExtension(base)],
                             output_format="html")
    return (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
            f"<style>{_CSS}</style></head><body>\n{body}\n</body></html>\n")
