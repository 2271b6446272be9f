"""The paper-layout summary of a run folder's episodes, and the derived tables written from them.

For each (policy, checkpoint, method) and each seed, the success rate (%) per task over that seed's episodes, and the
seed's average over the group's tasks (a seed missing one of them has no average); then the mean and the *sample*
standard deviation (ddof = 1) of those per-seed rates across seeds. With one seed the std is undefined: NaN in the
CSV, omitted (no "±") in the Markdown. The same block is repeated for success at *any* step (an episode whose
``first_success_step`` is set), labelled as such; the paper reports final-step success.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import pandas as pd
import pyarrow.parquet as pq

from simpler_scale.results.episodes import GROUP_COLUMNS, ResultsStore, parquet_table
from simpler_scale.results.folder import PARQUET_FILE, SUMMARY_CSV, SUMMARY_MARKDOWN, write_atomically

TASK_ORDER = ("spoon", "carrot", "cube", "eggplant")  # the paper's column order
AVERAGE = "average"
ANY_STEP_PREFIX = "any_step_"


def ordered_tasks(tasks: Iterable[str]) -> list[str]:
    """The paper's task order, then any other task names alphabetically."""
    present = set(tasks)
    return [t for t in TASK_ORDER if t in present] + sorted(present - set(TASK_ORDER))



def _rate_columns(tasks: list[str], prefix: str = "") -> list[str]:
    names = [f"{prefix}{task}" for task in [*tasks, AVERAGE]]
    return [column for name in names for column in (name, f"{name}_std")]


def summarize(frame: pd.DataFrame) -> pd.DataFrame:
    """One row per (policy, checkpoint, method): ``seeds``, ``episodes``, then for each task (paper order) and the
    ``average`` the mean success rate % over seeds and ``<name>_std``; the same with ``any_step_`` prefixed for
    success at any step. See the module docstring for the statistics."""
    tasks = ordered_tasks(frame["task"].unique()) if len(frame) else []
    columns = [*GROUP_COLUMNS, "seeds", "episodes", *_rate_columns(tasks), *_rate_columns(tasks, ANY_STEP_PREFIX)]
    if not len(frame):
        return pd.DataFrame(columns=columns)
    frame = frame.assign(any_step_success=frame["first_success_step"].notna() | frame["success"].astype(bool))
    rows = []
    for keys, group in frame.groupby(list(GROUP_COLUMNS), sort=False, dropna=False):
        row: dict[str, Any] = dict(zip(GROUP_COLUMNS, keys, strict=True))
        row["seeds"], row["episodes"] = group["seed"].nunique(), len(group)
        group_tasks = ordered_tasks(group["task"].unique())
        for outcome, prefix in (("success", ""), ("any_step_success", ANY_STEP_PREFIX)):
            per_seed = group.pivot_table(index="seed", columns="task", values=outcome, aggfunc="mean") * 100.0
            per_seed = per_seed.reindex(columns=group_tasks)
            per_seed[AVERAGE] = per_seed.mean(axis=1, skipna=False)
            for name in [*group_tasks, AVERAGE]:
                rates = per_seed[name].dropna()
                row[f"{prefix}{name}"] = rates.mean() if len(rates) else math.nan
                row[f"{prefix}{name}_std"] = rates.std(ddof=1) if len(rates) > 1 else math.nan
        rows.append(row)
    return pd.DataFrame(rows).reindex(columns=columns)


def format_cell(mean: float, std: float) -> str:
    if pd.isna(mean):
        return ""
    return f"{mean:.1f}" if pd.isna(std) else f"{mean:.1f} ± {std:.1f}"


def summary_markdown(summary: pd.DataFrame, labels: Sequence[str] = GROUP_COLUMNS) -> str:
    """The summary as two Markdown tables (final-step success, then any-step success), "mean ± std" over seeds.

    ``labels`` are the leading identifying columns (``compare`` adds its ``run`` column)."""
    counts = ("seeds", "episodes")
    tasks = ordered_tasks(c for c in summary.columns if c not in (*labels, *counts, AVERAGE)
                          and not c.endswith("_std") and not c.startswith(ANY_STEP_PREFIX))
    sections = []
    for title, prefix in (("Success rate (%), final step, mean ± sample std over seeds", ""),
                          ("Success rate (%) at ANY step (not the paper's metric), mean ± sample std over seeds",
                           ANY_STEP_PREFIX)):
        header = [*labels, *counts, *tasks, AVERAGE]
        lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for _, row in summary.iterrows():
            cells = [str(row[c]) for c in (*labels, *counts)]
            cells += [format_cell(row[f"{prefix}{name}"], row[f"{prefix}{name}_std"]) for name in [*tasks, AVERAGE]]
            lines.append("| " + " | ".join(cells) + " |")
        sections.append("\n".join(lines))
    return "\n\n".join(sections)


def write_tables(store: ResultsStore) -> pd.DataFrame:
    """Rewrites a run folder's ``episodes.parquet``, ``summary.md`` and ``summary.csv`` from its JSONL (each
    atomically); returns the summary."""
    frame = store.frame()
    summary = summarize(frame)
    store.run_dir.mkdir(parents=True, exist_ok=True)
    write_atomically(store.run_dir / PARQUET_FILE, lambda p: pq.write_table(parquet_table(frame), p))
    write_atomically(store.run_dir / SUMMARY_CSV, lambda p: summary.to_csv(p, index=False))
    markdown = summary_markdown(summary)
    write_atomically(store.run_dir / SUMMARY_MARKDOWN, lambda p: p.write_text(markdown + "\n"))
    return summary
