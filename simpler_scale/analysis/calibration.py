"""Uncertainty calibration of runs: does the policy's uncertainty predict its failures?

Per run (one run folder = one policy/checkpoint/method):

- success rate by episode-average p_max (``p_max_mean``) in quantile bins with their counts and Wilson 95 % CIs,
  the paper's correlation figure: deciles once there are ``min_per_bin`` (10) episodes per bin, fewer bins below;
- AUROC of ``u_mean``, ``u_max`` and ``1 − p_max_mean`` as predictors of *failure* (higher score = more likely to
  fail), per task and over all tasks, with a 95 % stratified bootstrap percentile CI (``stats.bootstrap_interval``).
  With one class only, or no predictor values (e.g. the scripted expert has no uncertainty), the AUROC is undefined
  and reported as such;
- mean u_t and γ_t per control step for successful vs failed episodes, with mean ± 1.96·SEM bands (steps without a
  model call, e.g. served from π0-FAST's chunk queue, carry no u_t and are left out of their step's mean);
- with several runs, one comparison row per run (success rate, mean uncertainty, γ, p_max and the overall AUROCs).

``analyze`` writes ``analysis.md``, ``analysis.csv`` (the tables stacked in long form: a ``section`` column —
``comparison``, ``auroc``, ``pmax_bins`` or ``over_time`` — and the columns of that section) and ``FIGURES``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from simpler_scale.analysis.plots import Bars, error_bars, grouped_bars, saved_figure
from simpler_scale.analysis.runs import ALL_TASKS, AnalysisError, Run, load_runs
from simpler_scale.analysis.stats import Z_95, auroc, bootstrap_interval, wilson_interval
from simpler_scale.results.episodes import GROUP_COLUMNS
from simpler_scale.results.folder import FolderError, prepare_folder
from simpler_scale.results.summary import ordered_tasks

PREDICTORS = ("u_mean", "u_max", "1-p_max_mean")
OVER_TIME_SERIES = ("u", "gamma")
FIGURES = ("success_by_pmax.png", "auroc.png", "uncertainty_over_time.png")
BIN_COLUMNS = ("run", "bin", "p_max_low", "p_max_high", "episodes", "successes", "success_rate", "ci_low", "ci_high")
OVER_TIME_COLUMNS = ("run", "series", "outcome", "step", "episodes", "mean", "band_low", "band_high")


def _undefined_reason(values: pd.Series, failed: pd.Series) -> str:
    if not len(values):
        return "undefined: no predictor values"
    if failed.all():
        return "undefined: only failures"
    if not failed.any():
        return "undefined: only successes"
    return ""


def auroc_table(run: Run, resamples: int, seed: int) -> pd.DataFrame:
    """One row per (task or ``all``, predictor): counts, the AUROC for failure, its CI, and why it is undefined."""
    scored = run.episodes.assign(**{"1-p_max_mean": 1.0 - run.episodes["p_max_mean"]})
    rows = []
    for task in [*ordered_tasks(scored["task"].unique()), ALL_TASKS]:
        episodes = scored if task == ALL_TASKS else scored[scored["task"] == task]
        for predictor in PREDICTORS:
            valid = episodes[episodes[predictor].notna()]
            failed = ~valid["success"]
            values = valid[predictor].to_numpy()
            estimate = auroc(values, failed.to_numpy())
            low, high = bootstrap_interval(values, failed.to_numpy(), resamples, seed)
            rows.append({"run": run.label, "task": task, "predictor": predictor, "episodes": len(valid),
                         "failures": int(failed.sum()), "auroc": estimate, "ci_low": low, "ci_high": high,
                         "note": _undefined_reason(valid[predictor], failed)})
    return pd.DataFrame(rows)


def pmax_bins(run: Run, max_bins: int = 10, min_per_bin: int = 10) -> pd.DataFrame:
    """Success rate per quantile bin of ``p_max_mean``: ``min(max_bins, episodes // min_per_bin)`` bins (at least
    one), fewer when ties make quantile edges coincide; each with its range, counts and Wilson 95 % CI."""
    episodes = run.episodes[run.episodes["p_max_mean"].notna()]
    if episodes.empty:
        return pd.DataFrame(columns=list(BIN_COLUMNS))
    count = max(1, min(max_bins, len(episodes) // min_per_bin))
    p_max = episodes["p_max_mean"]
    if p_max.nunique() > 1:
        bins = pd.qcut(p_max, count, labels=False, duplicates="drop")
    else:  # one value: no quantile edges to cut at
        bins = pd.Series(0, index=p_max.index)
    rows = []
    for number, members in episodes.groupby(bins, sort=True):
        successes, n = int(members["success"].sum()), len(members)
        low, high = wilson_interval(successes, n)
        rows.append({"run": run.label, "bin": int(number) + 1, "p_max_low": float(members["p_max_mean"].min()),
                     "p_max_high": float(members["p_max_mean"].max()), "episodes": n, "successes": successes,
                     "success_rate": successes / n, "ci_low": low, "ci_high": high})
    return pd.DataFrame(rows)


def over_time(run: Run) -> pd.DataFrame:
    """Mean u_t and γ_t per step for successful and failed episodes, with mean ± 1.96·SEM bands (needs the run's
    steps: ``load_run(..., steps=True)``)."""
    rows = []
    for series in OVER_TIME_SERIES:
        for succeeded, group in run.steps[run.steps[series].notna()].groupby("episode_success"):
            stats = group.groupby("step")[series].agg(["mean", "sem", "count"])
            half = Z_95 * stats["sem"].fillna(0.0)
            rows.append(pd.DataFrame({
                "run": run.label, "series": series, "outcome": "success" if succeeded else "failure",
                "step": stats.index.astype(int), "episodes": stats["count"].astype(int), "mean": stats["mean"],
                "band_low": stats["mean"] - half, "band_high": stats["mean"] + half}))
    columns = list(OVER_TIME_COLUMNS)
    return pd.concat(rows, ignore_index=True)[columns] if rows else pd.DataFrame(columns=columns)


def comparison_row(run: Run, aurocs: pd.DataFrame) -> dict:
    episodes = run.episodes
    row = {"run": run.label, **{c: episodes[c].iloc[0] for c in GROUP_COLUMNS}, "episodes": len(episodes),
           "success_rate": float(episodes["success"].mean()), "u_mean": episodes["u_mean"].mean(),
           "gamma_mean": episodes["gamma_mean"].mean(), "p_max_mean": episodes["p_max_mean"].mean()}
    overall = aurocs[(aurocs["run"] == run.label) & (aurocs["task"] == ALL_TASKS)].set_index("predictor")
    for predictor in PREDICTORS:
        row[f"auroc_{predictor}"] = overall.loc[predictor, "auroc"]
    return row


def _number(value: float, digits: int = 3) -> str:
    return "" if pd.isna(value) else f"{value:.{digits}f}"


def _auroc_cell(row) -> str:
    if row.note:
        return row.note
    return f"{row.auroc:.3f} [{row.ci_low:.3f}, {row.ci_high:.3f}]"


def report_markdown(comparison: pd.DataFrame, aurocs: pd.DataFrame, bins: pd.DataFrame, resamples: int) -> str:
    lines = ["## Runs", "", "| run | policy | checkpoint | method | episodes | success % | mean u_mean | mean γ | "
             "mean p_max | AUROC u_mean | AUROC u_max | AUROC 1 − p_max_mean |", "|" + "---|" * 12]
    for _, row in comparison.iterrows():
        lines.append(f"| {row.run} | {row.policy} | {row.checkpoint} | {row.method} | {row.episodes} | "
                     f"{100 * row.success_rate:.1f} | {_number(row.u_mean)} | {_number(row.gamma_mean)} | "
                     f"{_number(row.p_max_mean)} | " + " | ".join(
                         _number(row[f"auroc_{p}"]) or "undefined" for p in PREDICTORS)
                     + " |")
    lines += ["", f"## AUROC for failure (95 % stratified bootstrap CI, {resamples} resamples)", "",
              "| run | task | episodes | failures | " + " | ".join(PREDICTORS) + " |", "|" + "---|" * 7]
    for (run, task), group in aurocs.groupby(["run", "task"], sort=False):
        cells = [_auroc_cell(row) for row in group.itertuples()]
        lines.append(f"| {run} | {task} | {group['episodes'].max()} | {group['failures'].max()} | "
                     + " | ".join(cells) + " |")
    lines += ["", "## Success rate by episode-average p_max (quantile bins, Wilson 95 % CI)", "",
              "| run | bin | p_max range | episodes | successes | success % | 95 % CI |", "|" + "---|" * 7]
    for row in bins.itertuples():
        lines.append(f"| {row.run} | {row.bin} | {row.p_max_low:.3f} – {row.p_max_high:.3f} | {row.episodes} | "
                     f"{row.successes} | {100 * row.success_rate:.1f} | [{100 * row.ci_low:.1f}, "
                     f"{100 * row.ci_high:.1f}] |")
    if bins.empty:
        lines.append("| (no episode has p_max values) |||||||")
    return "\n".join(lines)


def plot_figures(runs: Sequence[Run], aurocs: pd.DataFrame, bins: pd.DataFrame, series: pd.DataFrame,
                 out: Path) -> list[Path]:
    paths = [out / name for name in FIGURES]
    with saved_figure(paths[0], figsize=(6.5, 4.2)) as axes:
        axis = axes[0][0]
        for index, (label, group) in enumerate(bins.groupby("run", sort=False)):
            centre = (group["p_max_low"] + group["p_max_high"]) / 2
            rate = 100 * group["success_rate"]
            axis.errorbar(centre, rate, yerr=error_bars(rate - 100 * group["ci_low"], 100 * group["ci_high"] - rate),
                          capsize=3, marker="o", color=f"C{index}", label=label)
        axis.set(xlabel="episode-average p_max (quantile bin centre)", ylabel="success rate (%), Wilson 95 % CI",
                 ylim=(0, 100), title="success rate by episode-average p_max")
        if len(bins):
            axis.legend(fontsize=8)

    overall = aurocs[aurocs["task"] == ALL_TASKS]
    with saved_figure(paths[1], figsize=(6.5, 4.2)) as axes:
        axis = axes[0][0]
        series_bars = []
        for index, run in enumerate(runs):
            rows = overall[overall["run"] == run.label].set_index("predictor").reindex(list(PREDICTORS))
            series_bars.append(Bars(run.label, rows["auroc"].fillna(0), rows["auroc"] - rows["ci_low"],
                                    rows["ci_high"] - rows["auroc"], f"C{index}"))
        grouped_bars(axis, PREDICTORS, series_bars)
        axis.axhline(0.5, color="black", linewidth=0.8, linestyle="--")
        axis.set(ylim=(0, 1), ylabel="AUROC for failure, bootstrap 95 % CI", title="failure prediction, all tasks")
        axis.legend(fontsize=8)

    with saved_figure(paths[2], len(runs), 2, figsize=(11, 3.4 * len(runs))) as axes:
        for row_axes, run in zip(axes, runs, strict=True):
            for axis, name, label in zip(row_axes, OVER_TIME_SERIES, ("u_t", "γ_t"), strict=True):
                for outcome, colour in (("success", "C2"), ("failure", "C3")):
                    line = series[(series["run"] == run.label) & (series["series"] == name)
                                  & (series["outcome"] == outcome)]
                    if line.empty:
                        continue
                    axis.plot(line["step"], line["mean"], color=colour, label=f"{outcome} (mean ± 1.96 SEM)")
                    axis.fill_between(line["step"], line["band_low"], line["band_high"], color=colour, alpha=0.25)
                axis.set(xlabel="control step", ylabel=label, title=f"{run.label}: mean {label}")
                if axis.has_data():
                    axis.legend(fontsize=8)
    return paths


@dataclass
class Analysis:
    out: Path
    report: str  # the Markdown of analysis.md
    comparison: pd.DataFrame
    aurocs: pd.DataFrame
    bins: pd.DataFrame
    over_time: pd.DataFrame


def analyze(run_dirs: Sequence[Path], out: Path | None = None, *, resamples: int = 1000, seed: int = 0,
            max_bins: int = 10, min_per_bin: int = 10) -> Analysis:
    """Runs the analysis and writes its files to ``out`` (default: an ``analysis`` folder in the first run); raises
    ``AnalysisError`` for a folder that cannot be read and for an ``out`` that cannot be written."""
    runs = load_runs(run_dirs, steps=True)
    out = Path(out) if out is not None else runs[0].path / "analysis"
    try:
        prepare_folder(out)
    except FolderError as error:
        raise AnalysisError(f"cannot write the analysis to {out}: {error}") from None
    aurocs = pd.concat([auroc_table(r, resamples, seed) for r in runs], ignore_index=True)
    bins = pd.concat([pmax_bins(r, max_bins, min_per_bin) for r in runs], ignore_index=True)
    series = pd.concat([over_time(r) for r in runs], ignore_index=True)
    comparison = pd.DataFrame([comparison_row(r, aurocs) for r in runs])
    report = report_markdown(comparison, aurocs, bins, resamples)
    tables = pd.concat([table.assign(section=name) for name, table in (
        ("comparison", comparison), ("auroc", aurocs), ("pmax_bins", bins), ("over_time", series))
        if not table.empty], ignore_index=True)
    tables = tables[["section", *[c for c in tables.columns if c != "section"]]].convert_dtypes()
    try:
        (out / "analysis.md").write_text(report + "\n")
        tables.to_csv(out / "analysis.csv", index=False)
        plot_figures(runs, aurocs, bins, series, out)
    except OSError as error:
        raise AnalysisError(f"cannot write the analysis to {out}: {error.strerror or error}") from error
    return Analysis(out, report, comparison, aurocs, bins, series)


def key_numbers(analysis: Analysis) -> str:
    """The printed summary: each run's success rate, p_max bins and overall AUROCs for failure."""
    lines = []
    for row in analysis.comparison.itertuples():
        bins = analysis.bins[analysis.bins["run"] == row.run]
        lines.append(f"{row.run}: {row.episodes} episodes, success {100 * row.success_rate:.1f} %, "
                     f"{len(bins)} p_max bin(s)")
        overall = analysis.aurocs[(analysis.aurocs["run"] == row.run) & (analysis.aurocs["task"] == ALL_TASKS)]
        for item in overall.itertuples():
            lines.append(f"  AUROC for failure, {item.predictor}: {_auroc_cell(item)}")
    return "\n".join(lines)
