"""Compare runs: ``python -m simpler_scale.compare RUN_DIR [RUN_DIR ...] [--out DIR]``.

Prints each run's summary row side by side, then for every run against the first (the baseline) the difference in
success rate per task and over all matched episodes, with a 95 % confidence interval.

Episodes are paired by (task, episode_id, seed): both runs faced the same initial scene, so their outcomes are
correlated and an interval for independent samples would be too wide. The interval is Newcombe's hybrid score
interval for the difference of paired proportions (method 10 of Newcombe, R. G. (1998), "Improved confidence
intervals for the difference between binomial proportions based on paired data", Statistics in Medicine 17,
2635-2650; as given in Fagerland, Lydersen & Laake (2017), "Statistical Analysis of Contingency Tables", ch. 8,
"Newcombe square-and-add"): Wilson score intervals for the two marginal rates combined with the estimated
correlation φ of the pair. Episodes present in only one of the two runs are counted, reported and left out.
The "all" row pools every matched episode; it equals the mean of the task rows when each task has the same number
of matched episodes (the benchmark's design).

The report says plainly what it could not compare: a run with no episode in common with the baseline gets a warning
and no difference table; when the runs cover different task sets, the side-by-side table and its averages use only
the tasks every run has, and say which tasks were left out.

Writes ``compare.md`` (the tables), ``compare.csv`` (the differences) and ``compare.png`` (success rates per task
with Wilson 95 % intervals, and the paired differences with their intervals) to ``--out`` (default: a ``compare``
folder in the baseline run), and says on stderr where. Exit code 2 with a message for folders without results and for
an ``--out`` that cannot be a folder (an existing file, a read-only parent).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from simpler_scale.results.episodes import EPISODE_KEY, GROUP_COLUMNS, ResultsStore
from simpler_scale.results.folder import EPISODES_FILE
from simpler_scale.results.summary import ordered_tasks, summarize, summary_markdown

Z_95 = 1.959963984540054  # the standard normal's 97.5 % quantile
ALL_TASKS = "all"
DIFFERENCE_COLUMNS = ("run", "baseline", "task", "pairs", "baseline_rate", "run_rate", "difference", "ci_low",
                      "ci_high", "only_run_succeeds", "only_baseline_succeeds")


class CompareError(ValueError):
    """Input that cannot be compared (a folder without results, ambiguous episode keys)."""


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson's score interval for a binomial proportion (no continuity correction)."""
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # exact at the edges: rounding would otherwise put the bound a hair inside the rate (a negative error bar)
    lower = 0.0 if successes == 0 else max(0.0, min(p, centre - half))
    upper = 1.0 if successes == n else min(1.0, max(p, centre + half))
    return lower, upper


def paired_difference_interval(a: int, b: int, c: int, d: int, z: float = Z_95) -> tuple[float, float, float]:
    """Newcombe's (1998, method 10) interval for p1 − p2 from a paired 2×2 table; returns (estimate, lower, upper).

    a: both succeed, b: only the first succeeds, c: only the second succeeds, d: both fail; p1 = (a+b)/n and
    p2 = (a+c)/n. φ is the phi coefficient of the table with Newcombe's adjustment (ad − bc reduced by n/2 when it
    exceeds n/2, zero in between, unchanged when negative; zero when a margin is empty).
    """
    n = a + b + c + d
    if n == 0:
        return math.nan, math.nan, math.nan
    p1, p2 = (a + b) / n, (a + c) / n
    l1, u1 = wilson_interval(a + b, n, z)
    l2, u2 = wilson_interval(a + c, n, z)
    margins = (a + b) * (c + d) * (a + c) * (b + d)
    phi = 0.0
    if margins:
        cross = a * d - b * c
        adjusted = cross - n / 2 if cross > n / 2 else (0.0 if cross >= 0 else cross)
        phi = adjusted / math.sqrt(margins)
    estimate = p1 - p2
    lower = estimate - math.sqrt(max(0.0, (p1 - l1) ** 2 + (u2 - p2) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2)))
    upper = estimate + math.sqrt(max(0.0, (p2 - l2) ** 2 + (u1 - p1) ** 2 - 2 * phi * (p2 - l2) * (u1 - p1)))
    return estimate, max(-1.0, lower), min(1.0, upper)


@dataclass
class Run:
    label: str
    path: Path
    frame: pd.DataFrame


def load_run(path: Path) -> Run:
    if not path.is_dir():
        raise CompareError(f"{path} is not a folder; pass run folders written by `python -m simpler_scale.run`")
    store = ResultsStore(path)
    if not store.path.exists():
        raise CompareError(f"{path} holds no {EPISODES_FILE}; is it a run folder of `python -m simpler_scale.run`?")
    frame = store.frame()
    if frame.empty:
        raise CompareError(f"{store.path} holds no finished episode yet")
    duplicated = frame.duplicated(list(EPISODE_KEY))
    if duplicated.any():
        groups = ", ".join("/".join(map(str, g)) for g in frame[list(GROUP_COLUMNS)].drop_duplicates().values)
        raise CompareError(f"{path}: {int(duplicated.sum())} episode(s) share a (task, episode_id, seed) key "
                           f"(policy/checkpoint/method groups: {groups}); compare needs one method per run folder")
    return Run(label=path.name or str(path), path=path, frame=frame)


def paired_table(baseline: Run, run: Run) -> tuple[pd.DataFrame, int, int]:
    """Per-task and pooled paired differences of ``run`` − ``baseline`` (in percentage points), plus the numbers of
    episodes only the baseline and only the run have."""
    key = list(EPISODE_KEY)
    merged = baseline.frame[[*key, "success"]].merge(run.frame[[*key, "success"]], on=key, how="outer",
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


def _error_bars(below, above) -> np.ndarray:
    """matplotlib's (2, N) ``yerr``: non-negative and finite (a bar without data gets none)."""
    return np.clip(np.nan_to_num(np.asarray([below, above], dtype=float), nan=0.0), 0.0, None)


def success_rates(outcomes: list[pd.Series]) -> tuple[list[float], np.ndarray]:
    """Each outcome series' success rate (%) and its Wilson 95 % interval as matplotlib's (2, N) ``yerr``."""
    rates, below, above = [], [], []
    for series in outcomes:
        series = series.astype(bool)
        low, high = wilson_interval(int(series.sum()), len(series))
        rate = series.mean() if len(series) else math.nan
        rates.append(100 * rate)
        below.append(100 * (rate - low))
        above.append(100 * (high - rate))
    return rates, _error_bars(below, above)


def plot(runs: list[Run], differences: pd.DataFrame, path: Path) -> None:
    """Grouped bars of each run's per-task success rate (Wilson 95 % CI), and the paired differences vs the baseline."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = ordered_tasks(pd.concat([r.frame["task"] for r in runs]).unique())
    panels = 2 if len(differences) and differences["pairs"].gt(0).any() else 1
    figure, axes = plt.subplots(1, panels, figsize=(6 * panels + 1, 4.2), squeeze=False)
    width = 0.8 / len(runs)
    rates_axis = axes[0][0]
    for index, run in enumerate(runs):
        rates, errors = success_rates([run.frame.loc[run.frame["task"] == task, "success"] for task in tasks])
        positions = [t + (index - (len(runs) - 1) / 2) * width for t in range(len(tasks))]
        rates_axis.bar(positions, rates, width, yerr=errors, capsize=3, label=run.label, color=f"C{index}")
    rates_axis.set_xticks(range(len(tasks)), tasks)
    rates_axis.set_ylim(0, 100)
    rates_axis.set_ylabel("success rate (%), Wilson 95 % CI")
    rates_axis.set_title("success rate per task")
    rates_axis.legend(fontsize=8)
    if panels == 2:
        diff_axis = axes[0][1]
        others = [run.label for run in runs[1:]]
        width = 0.8 / len(others)
        labels = list(dict.fromkeys(differences["task"]))  # the tasks with pairs, then the pooled row
        for index, label in enumerate(others):
            rows = differences[differences["run"] == label].set_index("task").reindex(labels)
            positions = [t + (index - (len(others) - 1) / 2) * width for t in range(len(labels))]
            error = _error_bars(rows["difference"] - rows["ci_low"], rows["ci_high"] - rows["difference"])
            diff_axis.bar(positions, rows["difference"], width, yerr=error, capsize=3, label=f"{label} − baseline",
                          color=f"C{index + 1}")  # the run's colour in the left panel
        diff_axis.axhline(0, color="black", linewidth=0.8)
        diff_axis.set_xticks(range(len(labels)), labels)
        diff_axis.set_ylabel("difference (pp), paired Newcombe 95 % CI")
        diff_axis.set_title(f"vs baseline {runs[0].label}")
        diff_axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def common_tasks(runs: list[Run]) -> tuple[list[str], list[str]]:
    """The tasks every run has, and the lines naming the tasks some run lacks (empty when all runs agree)."""
    task_sets = [set(run.frame["task"]) for run in runs]
    common = set.intersection(*task_sets)
    notes = [f"{task} (only in {', '.join(r.label for r, tasks in zip(runs, task_sets, strict=True) if task in tasks)})"
             for task in ordered_tasks(set.union(*task_sets) - common)]
    return ordered_tasks(common), notes


def prepare_out(out: Path) -> Path:
    """Creates the output folder, or says in one line why it cannot be one."""
    if out.exists() and not out.is_dir():
        raise CompareError(f"--out {out} is an existing file; pass a folder for compare.md, compare.csv, compare.png")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".compare-write-test"
        probe.touch()
        probe.unlink()
    except OSError as error:
        raise CompareError(f"--out {out} cannot be written ({error.strerror or error}); pass a writable folder") \
            from None
    return out


def compare(run_dirs: list[Path], out: Path | None = None, warn=lambda message: None) -> str:
    """Runs the comparison, writes the outputs and returns the Markdown report; ``warn`` gets each caveat as a line
    (they are in the report too)."""
    runs = [load_run(Path(p)) for p in run_dirs]
    out = prepare_out(Path(out) if out is not None else runs[0].path / "compare")
    labels = [r.label for r in runs]
    if len(set(labels)) < len(labels):
        for run in runs:
            run.label = str(run.path)
    tasks, left_out = common_tasks(runs)
    warnings = []
    if not tasks:
        warnings.append("the runs have no task in common: there is nothing to compare side by side")
    elif left_out:
        warnings.append(f"the runs cover different tasks; the tables and averages below use only the tasks every "
                        f"run has ({', '.join(tasks)}). Left out: {'; '.join(left_out)}")
    summaries = []
    for run in runs:
        summary = summarize(run.frame[run.frame["task"].isin(tasks)])
        summary.insert(0, "run", run.label)
        summaries.append(summary)
    title = "## Runs" if not left_out else f"## Runs (common tasks only: {', '.join(tasks) or 'none'})"
    sections = [title, "", summary_markdown(pd.concat(summaries, ignore_index=True), ("run", *GROUP_COLUMNS))]
    tables = []
    for run in runs[1:]:
        table, only_base, only_run = paired_table(runs[0], run)
        heading = f"## {run.label} vs baseline {runs[0].label} (paired by task, episode_id, seed)"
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
    (out / "compare.md").write_text(report + "\n")
    differences.to_csv(out / "compare.csv", index=False)
    plot(runs, differences, out / "compare.png")
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m simpler_scale.compare", description=__doc__.split("\n")[0])
    parser.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR", help="run folders; the first is the "
                        "baseline")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: RUN_DIR[0]/compare)")
    args = parser.parse_args(argv)
    try:
        report = compare(args.run_dirs, args.out, warn=lambda message: print(f"warning: {message}", file=sys.stderr))
    except CompareError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(report)
    out = args.out if args.out is not None else args.run_dirs[0] / "compare"
    print(f"wrote {out / 'compare.md'}, {out / 'compare.csv'} and {out / 'compare.png'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
