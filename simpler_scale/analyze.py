"""Uncertainty analysis of runs: ``python -m simpler_scale.analyze RUN [RUN ...] [--out DIR]``.

Reads only each run folder's Parquet tables (``episodes.parquet`` and ``steps.parquet``; episodes are joined by
(task, episode_id, seed), so a step part left by an interrupted run without its episode row is ignored) and reports,
per run (one run folder = one policy/checkpoint/method):

- success rate by episode-average p_max (``p_max_mean``) in quantile bins with their counts and Wilson 95 % CIs,
  the paper's correlation figure: deciles once there are ``--min-per-bin`` (10) episodes per bin, fewer bins below;
- AUROC of ``u_mean``, ``u_max`` and ``1 − p_max_mean`` as predictors of *failure* (higher score = more likely to
  fail), per task and over all tasks, with a 95 % bootstrap percentile CI. The estimate is scikit-learn's
  ``roc_auc_score``; the bootstrap resamples failures and successes separately (stratified, so every resample has
  both classes) ``--bootstrap`` times from ``--seed``, and evaluates each resample's AUROC as the Mann–Whitney U
  statistic / (n_fail·n_success) (scipy, vectorised; the same number ``roc_auc_score`` gives, ties counting ½). With
  one class only, or no predictor values (e.g. the scripted expert has no uncertainty), the AUROC is undefined and
  reported as such;
- mean u_t and γ_t per control step for successful vs failed episodes, with mean ± 1.96·SEM bands (steps without a
  model call, e.g. served from π0-FAST's chunk queue, carry no u_t and are left out of their step's mean);
- with several runs, one comparison row per run (success rate, mean uncertainty, γ, p_max and the overall AUROCs).

Writes ``analysis.md``, ``analysis.csv`` (the tables stacked in long form: a ``section`` column — ``comparison``,
``auroc``, ``pmax_bins`` or ``over_time`` — and the columns of that section) and ``success_by_pmax.png``,
``auroc.png``, ``uncertainty_over_time.png`` to ``--out`` (default: an ``analysis`` folder in the first run); prints
the key numbers and where the files went. Exit code 2 with one message for a folder that is not a finished run, a
run without ``steps.parquet``, or an output folder that cannot be written.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.stats import mannwhitneyu
from sklearn.metrics import roc_auc_score

from simpler_scale.compare import Z_95, wilson_interval
from simpler_scale.results.episodes import EPISODE_KEY, GROUP_COLUMNS
from simpler_scale.results.folder import PARQUET_FILE, STEPS_FOLDER
from simpler_scale.results.steps import read_steps
from simpler_scale.results.summary import ordered_tasks

ALL_TASKS = "all"
PREDICTORS = ("u_mean", "u_max", "1-p_max_mean")
OVER_TIME_SERIES = ("u", "gamma")
FIGURES = ("success_by_pmax.png", "auroc.png", "uncertainty_over_time.png")
NEEDED_EPISODE_COLUMNS = (*GROUP_COLUMNS, *EPISODE_KEY, "success", "u_mean", "u_max", "gamma_mean", "p_max_mean")


class AnalyzeError(ValueError):
    """Input that cannot be analysed (not a finished run folder, no per-step table)."""


@dataclass
class Run:
    label: str
    path: Path
    episodes: pd.DataFrame  # NEEDED_EPISODE_COLUMNS plus the predictor columns
    steps: pd.DataFrame  # the steps of those episodes, with their final ``episode_success``


def load_run(path: Path) -> Run:
    if not path.is_dir():
        raise AnalyzeError(f"{path} is not a folder; pass run folders written by `python -m simpler_scale.run`")
    if not (path / PARQUET_FILE).is_file():
        raise AnalyzeError(f"{path} holds no {PARQUET_FILE}; is it a finished run folder of "
                           "`python -m simpler_scale.run`?")
    if not (path / STEPS_FOLDER).is_dir():
        raise AnalyzeError(f"{path} holds no {STEPS_FOLDER} (the per-step table); runs made before it existed "
                           "cannot be analysed: run them again")
    episodes = pd.read_parquet(path / PARQUET_FILE)
    missing = [c for c in NEEDED_EPISODE_COLUMNS if c not in episodes.columns]
    if missing:
        raise AnalyzeError(f"{path / PARQUET_FILE} lacks the column(s) {', '.join(missing)}; run it again")
    if episodes.empty:
        raise AnalyzeError(f"{path / PARQUET_FILE} holds no finished episode yet")
    episodes = episodes[list(NEEDED_EPISODE_COLUMNS)].astype({
        "success": bool, "episode_id": int, "seed": int, **dict.fromkeys(NEEDED_EPISODE_COLUMNS[-4:], float)})
    episodes["1-p_max_mean"] = 1.0 - episodes["p_max_mean"]
    outcomes = episodes[[*EPISODE_KEY, "success"]].rename(columns={"success": "episode_success"})
    steps = read_steps(path).merge(outcomes, on=list(EPISODE_KEY), how="inner")
    return Run(label=path.name or str(path), path=path, episodes=episodes, steps=steps)


def auroc(scores: np.ndarray, failed: np.ndarray) -> float:
    """AUROC of ``scores`` for predicting ``failed``; NaN when only one class is present."""
    failed = np.asarray(failed, dtype=bool)
    if failed.all() or not failed.any():
        return math.nan
    return float(roc_auc_score(failed, np.asarray(scores, dtype=float)))


def bootstrap_interval(scores: np.ndarray, failed: np.ndarray, resamples: int = 1000, seed: int = 0,
                       level: float = 0.95) -> tuple[float, float]:
    """Stratified bootstrap percentile interval of the AUROC (see the module docstring); NaNs for one class."""
    scores, failed = np.asarray(scores, dtype=float), np.asarray(failed, dtype=bool)
    positives, negatives = scores[failed], scores[~failed]
    if not len(positives) or not len(negatives):
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    drawn_positives = rng.choice(positives, size=(resamples, len(positives)))
    drawn_negatives = rng.choice(negatives, size=(resamples, len(negatives)))
    u_statistic = mannwhitneyu(drawn_positives, drawn_negatives, axis=1, method="asymptotic").statistic
    aurocs = u_statistic / (len(positives) * len(negatives))
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(aurocs, [tail, 100 - tail])
    return float(low), float(high)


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
    rows = []
    tasks = ordered_tasks(run.episodes["task"].unique())
    for task in [*tasks, ALL_TASKS]:
        episodes = run.episodes if task == ALL_TASKS else run.episodes[run.episodes["task"] == task]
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
        return pd.DataFrame(columns=["run", "bin", "p_max_low", "p_max_high", "episodes", "successes",
                                     "success_rate", "ci_low", "ci_high"])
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
    """Mean u_t and γ_t per step for successful and failed episodes, with mean ± 1.96·SEM bands."""
    rows = []
    for series in OVER_TIME_SERIES:
        for succeeded, group in run.steps[run.steps[series].notna()].groupby("episode_success"):
            stats = group.groupby("step")[series].agg(["mean", "sem", "count"])
            half = Z_95 * stats["sem"].fillna(0.0)
            rows.append(pd.DataFrame({
                "run": run.label, "series": series, "outcome": "success" if succeeded else "failure",
                "step": stats.index.astype(int), "episodes": stats["count"].astype(int), "mean": stats["mean"],
                "band_low": stats["mean"] - half, "band_high": stats["mean"] + half}))
    columns = ["run", "series", "outcome", "step", "episodes", "mean", "band_low", "band_high"]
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


def plot_figures(runs: list[Run], aurocs: pd.DataFrame, bins: pd.DataFrame, series: pd.DataFrame,
                 out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = [out / name for name in FIGURES]
    figure, axis = plt.subplots(figsize=(6.5, 4.2))
    for index, (label, group) in enumerate(bins.groupby("run", sort=False)):
        centre = (group["p_max_low"] + group["p_max_high"]) / 2
        rate = 100 * group["success_rate"]
        error = [(rate - 100 * group["ci_low"]).clip(lower=0),  # Wilson bounds at 0 % / 100 % carry rounding error
                 (100 * group["ci_high"] - rate).clip(lower=0)]
        axis.errorbar(centre, rate, yerr=error, capsize=3, marker="o", color=f"C{index}", label=label)
    axis.set(xlabel="episode-average p_max (quantile bin centre)", ylabel="success rate (%), Wilson 95 % CI",
             ylim=(0, 100), title="success rate by episode-average p_max")
    if len(bins):
        axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(paths[0], dpi=120)
    plt.close(figure)

    overall = aurocs[aurocs["task"] == ALL_TASKS]
    figure, axis = plt.subplots(figsize=(6.5, 4.2))
    width = 0.8 / len(runs)
    for index, run in enumerate(runs):
        rows = overall[overall["run"] == run.label].set_index("predictor").reindex(list(PREDICTORS))
        positions = [p + (index - (len(runs) - 1) / 2) * width for p in range(len(PREDICTORS))]
        # a percentile interval need not contain the estimate; matplotlib takes only non-negative error lengths
        error = [(rows["auroc"] - rows["ci_low"]).fillna(0).clip(lower=0),
                 (rows["ci_high"] - rows["auroc"]).fillna(0).clip(lower=0)]
        axis.bar(positions, rows["auroc"].fillna(0), width, yerr=error, capsize=3, label=run.label, color=f"C{index}")
    axis.axhline(0.5, color="black", linewidth=0.8, linestyle="--")
    axis.set_xticks(range(len(PREDICTORS)), PREDICTORS)
    axis.set(ylim=(0, 1), ylabel="AUROC for failure, bootstrap 95 % CI", title="failure prediction, all tasks")
    axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(paths[1], dpi=120)
    plt.close(figure)

    figure, axes = plt.subplots(len(runs), 2, figsize=(11, 3.4 * len(runs)), squeeze=False)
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
    figure.tight_layout()
    figure.savefig(paths[2], dpi=120)
    plt.close(figure)
    return paths


@dataclass
class Analysis:
    out: Path
    report: str  # the Markdown of analysis.md
    comparison: pd.DataFrame
    aurocs: pd.DataFrame
    bins: pd.DataFrame
    over_time: pd.DataFrame


def analyze(run_dirs: list[Path], out: Path | None = None, *, resamples: int = 1000, seed: int = 0,
            max_bins: int = 10, min_per_bin: int = 10) -> Analysis:
    """Runs the analysis and writes its files (see the module docstring)."""
    runs = [load_run(Path(p)) for p in run_dirs]
    if len({r.label for r in runs}) < len(runs):
        for run in runs:
            run.label = str(run.path)
    aurocs = pd.concat([auroc_table(r, resamples, seed) for r in runs], ignore_index=True)
    bins = pd.concat([pmax_bins(r, max_bins, min_per_bin) for r in runs], ignore_index=True)
    series = pd.concat([over_time(r) for r in runs], ignore_index=True)
    comparison = pd.DataFrame([comparison_row(r, aurocs) for r in runs])
    report = report_markdown(comparison, aurocs, bins, resamples)
    tables = pd.concat([table.assign(section=name) for name, table in (
        ("comparison", comparison), ("auroc", aurocs), ("pmax_bins", bins), ("over_time", series))
        if not table.empty], ignore_index=True)
    out = Path(out) if out is not None else runs[0].path / "analysis"
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "analysis.md").write_text(report + "\n")
        tables = tables[["section", *[c for c in tables.columns if c != "section"]]].convert_dtypes()
        tables.to_csv(out / "analysis.csv", index=False)
        plot_figures(runs, aurocs, bins, series, out)
    except OSError as error:
        raise AnalyzeError(f"cannot write the analysis to {out}: {error.strerror or error}") from error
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m simpler_scale.analyze", description=__doc__.split("\n")[0])
    parser.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN", help="run folders (one method each)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: RUN[0]/analysis)")
    parser.add_argument("--bootstrap", type=int, default=1000, metavar="N", help="bootstrap resamples (default 1000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap (default 0)")
    parser.add_argument("--bins", type=int, default=10, help="most p_max bins (default 10: deciles)")
    parser.add_argument("--min-per-bin", type=int, default=10, help="fewest episodes per p_max bin on average")
    args = parser.parse_args(argv)
    for name in ("bootstrap", "bins", "min_per_bin"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    try:
        analysis = analyze(args.run_dirs, args.out, resamples=args.bootstrap, seed=args.seed,
                           max_bins=args.bins, min_per_bin=args.min_per_bin)
    except AnalyzeError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(key_numbers(analysis))
    print(f"wrote analysis.md, analysis.csv, {', '.join(FIGURES)} to {analysis.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
