"""Paired comparison of runs: every run against the first (the baseline), episode by episode.

Episodes are paired by (task, episode_id, seed): both runs faced the same initial scene, so the difference in success
rate gets Newcombe's paired interval (``stats.paired_difference_interval``). Episodes present in only one of the two
runs are counted, reported and left out. The "all" row pools every matched episode; it equals the mean of the task
rows when each task has the same number of matched episodes (the benchmark's design).

The report says plainly what it could not compare: a run with no episode in common with the baseline gets a warning
and no difference table; when the runs cover different task sets, the side-by-side table and its averages use only
the tasks every run has, and say which tasks were left out.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import pandas as pd

from simpler_scale.analysis.plots import Bars, grouped_bars, saved_figure, success_bars
from simpler_scale.analysis.runs import ALL_TASKS, MIXED_SIMS_WARNING, Run, load_runs, mixed_sims
from simpler_scale.analysis.stats import paired_difference_interval
from simpler_scale.results.episodes import EPISODE_KEY, GROUP_COLUMNS
from simpler_scale.results.folder import prepare_folder
from simpler_scale.results.summary import ordered_tasks, summarize, summary_markdown

COMPARE_FILES = ("compare.md", "compare.csv", "compare.png")
DIFFERENCE_COLUMNS = ("run", "baseline", "task", "pairs", "baseline_rate", "run_rate", "difference", "ci_low",
                      "ci_high", "only_run_succeeds", "only_baseline_succeeds")


def paired_table(baseline: Run, run: Run) -> tuple[pd.DataFrame, int, int]:
    """Per-task and pooled paired differences of ``run`` − ``baseline`` (in percentage points), plus the numbers of
    episodes only the baseline and only the run have."""
    key = list(EPISODE_KEY)
    merged = baseline.episodes[[*key, "success"]].merge(run.episodes[[*key, "success"]], on=key, how="outer",
                                                        suffixes=("_base", "_run"), indicator=True)
    only_base = int((merged["_merge"] == "left_only").sum())
    only_run = int((merged["_merge"] == "right_only").sum())
    matched = merged[merged["_merge"] == "both"]
    rows = []
    for task in [*ordered_tasks(matched["task"].unique()), ALL_TASKS]:
        pairs = matched if task == ALL_TASKS else matched[matched["task"] == task]
        ran, base = pairs["success_run"].astype(bool), pairs["success_base"].astype(bool)
        a, b = int((ran & base).sum()), int((ran & ~base).sum())
        c, d = int((~ran & base).sum()), int((~ran & ~base).sum())
        estimate, lower, upper = paired_difference_interval(a, b, c, d)
        rows.append(dict(zip(DIFFERENCE_COLUMNS, (
            run.label, baseline.label, task, len(pairs), 100 * base.mean() if len(pairs) else math.nan,
            100 * ran.mean() if len(pairs) else math.nan, 100 * estimate, 100 * lower, 100 * upper, b, c),
            strict=True)))
    return pd.DataFrame(rows), only_base, only_run


def differences_markdown(table: pd.DataFrame) -> str:
    header = "| task | pairs | baseline % | run % | difference (pp) | 95 % CI (pp) | run-only / baseline-only successes |"
    lines = [header, "|---|---|---|---|---|---|---|"]
    for _, row in table.iterrows():
        lines.append(f"| {row.task} | {row.pairs} | {row.baseline_rate:.1f} | {row.run_rate:.1f} | "
                     f"{row.difference:+.1f} | [{row.ci_low:+.1f}, {row.ci_high:+.1f}] | "
                     f"{row.only_run_succeeds} / {row.only_baseline_succeeds} |")
    return "\n".join(lines)


def common_tasks(runs: Sequence[Run]) -> tuple[list[str], list[str]]:
    """The tasks every run has, and the lines naming the tasks some run lacks (empty when all runs agree)."""
    task_sets = [set(run.episodes["task"]) for run in runs]
    common = set.intersection(*task_sets)
    notes = [f"{task} (only in {', '.join(r.label for r, tasks in zip(runs, task_sets, strict=True) if task in tasks)})"
             for task in ordered_tasks(set.union(*task_sets) - common)]
    return ordered_tasks(common), notes


def plot_comparison(runs: Sequence[Run], differences: pd.DataFrame, path: Path) -> None:
    """Grouped bars of each run's per-task success rate (Wilson 95 % CI), and the paired differences vs the baseline."""
    tasks = ordered_tasks(pd.concat([r.episodes["task"] for r in runs]).unique())
    panels = 2 if len(differences) and differences["pairs"].gt(0).any() else 1
    with saved_figure(path, 1, panels, figsize=(6 * panels + 1, 4.2)) as axes:
        rates_axis = axes[0][0]
        grouped_bars(rates_axis, tasks, [
            success_bars(run.label, f"C{index}", [run.episodes.loc[run.episodes["task"] == task, "success"]
                                                  for task in tasks])
            for index, run in enumerate(runs)])
        rates_axis.set_ylim(0, 100)
        rates_axis.set_ylabel("success rate (%), Wilson 95 % CI")
        rates_axis.set_title("success rate per task")
        rates_axis.legend(fontsize=8)
        if panels == 2:
            diff_axis = axes[0][1]
            labels = list(dict.fromkeys(differences["task"]))  # the tasks with pairs, then the pooled row
            series = []
            for index, run in enumerate(runs[1:], start=1):
                rows = differences[differences["run"] == run.label].set_index("task").reindex(labels)
                series.append(Bars(f"{run.label} − baseline", rows["difference"], rows["difference"] - rows["ci_low"],
                                   rows["ci_high"] - rows["difference"], f"C{index}"))  # the run's left-panel colour
            grouped_bars(diff_axis, labels, series)
            diff_axis.axhline(0, color="black", linewidth=0.8)
            diff_axis.set_ylabel("difference (pp), paired Newcombe 95 % CI")
            diff_axis.set_title(f"vs baseline {runs[0].label}")
            diff_axis.legend(fontsize=8)


def compare(run_dirs: Sequence[Path], out: Path | None = None,
            warn: Callable[[str], None] = lambda message: None) -> str:
    """Compares the runs, writes ``COMPARE_FILES`` to ``out`` (default: a ``compare`` folder in the baseline run) and
    returns the Markdown report; ``warn`` gets each caveat as a line (they are in the report too). Raises
    ``AnalysisError`` for a folder that cannot be read, ``FolderError`` for an ``out`` that cannot be a folder."""
    runs = load_runs(run_dirs)
    out = prepare_folder(Path(out) if out is not None else runs[0].path / "compare")
    tasks, left_out = common_tasks(runs)
    warnings = []
    if not tasks:
        warnings.append("the runs have no task in common: there is nothing to compare side by side")
    elif left_out:
        warnings.append(f"the runs cover different tasks; the tables and averages below use only the tasks every "
                        f"run has ({', '.join(tasks)}). Left out: {'; '.join(left_out)}")
    labelled = mixed_sims(run.sim for run in runs)
    if labelled:
        warnings.append(MIXED_SIMS_WARNING)
    summaries = []
    for run in runs:
        summary = summarize(run.episodes[run.episodes["task"].isin(tasks)])
        summary.insert(0, "run", run.label)
        if labelled:
            summary.insert(1, "sim", run.sim)
        summaries.append(summary)
    title = "## Runs" if not left_out else f"## Runs (common tasks only: {', '.join(tasks) or 'none'})"
    labels = ("run", *(["sim"] if labelled else []), *GROUP_COLUMNS)
    sections = [title, "", summary_markdown(pd.concat(summaries, ignore_index=True), labels)]
    tables = []
    for run in runs[1:]:
        table, only_base, only_run = paired_table(runs[0], run)
        heading = f"## {run.label} vs baseline {runs[0].label} (paired by task, episode_id, seed)"
        if labelled:
            heading += f" [{run.sim} sim vs {runs[0].sim} sim]"
        unmatched = (f"Unmatched episodes, excluded: {only_base} only in {runs[0].label}, {only_run} only in "
                     f"{run.label}.")
        if table.loc[table["task"] == ALL_TASKS, "pairs"].item() == 0:
            warnings.append(f"{run.label} has no episode in common with the baseline {runs[0].label} (same task, "
                            f"episode_id and seed): no paired difference can be computed")
            sections += ["", heading, "", "**No paired episodes: nothing to compare.** " + unmatched]
            continue
        tables.append(table)
        if only_base or only_run:
            warnings.append(f"{run.label} vs {runs[0].label}: {only_base + only_run} episode(s) have no pair and are "
                            f"left out ({only_base} only in {runs[0].label}, {only_run} only in {run.label})")
        if left_out:
            table.loc[table["task"] == ALL_TASKS, "task"] = f"{ALL_TASKS} (common tasks)"
        sections += ["", heading, "", differences_markdown(table), "", unmatched]
    if warnings:
        sections = ["## Warnings", "", *(f"- {w}" for w in warnings), "", *sections]
    for message in warnings:
        warn(message)
    differences = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame(columns=DIFFERENCE_COLUMNS)
    report = "\n".join(sections)
    markdown, csv, png = (out / name for name in COMPARE_FILES)
    markdown.write_text(report + "\n")
    differences.to_csv(csv, index=False)
    plot_comparison(runs, differences, png)
    return report
