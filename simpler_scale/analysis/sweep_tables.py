"""A sweep's own outputs, made from its run folders: the paper's Table 3 and each method against its block's greedy.

An entry is ``(block, method, run_dir)``: the block is the policy and checkpoint as the sweep file names them, and
every block's rows are its greedy run first, then "+ method" rows in the sweep file's order. Runs without a finished
episode are left out (the tables of a sweep interrupted early are partial, not wrong).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import pandas as pd

from simpler_scale.analysis.paired import differences_markdown, paired_table
from simpler_scale.analysis.plots import grouped_bars, saved_figure, success_bars
from simpler_scale.analysis.runs import MIXED_SIMS_WARNING, AnalysisError, load_run, mixed_sims, sim_of
from simpler_scale.results.episodes import ResultsStore
from simpler_scale.results.summary import AVERAGE, format_cell, ordered_tasks, summarize

GREEDY = "greedy"
TABLE_MARKDOWN, TABLE_CSV, TABLE_PNG, DELTAS_MARKDOWN = "table.md", "table.csv", "table.png", "deltas.md"


class SweepEntry(NamedTuple):
    """One run of a sweep: its block (e.g. ``spatialvla (tiny)``), its decoding method and its run folder."""

    block: str
    method: str
    run_dir: Path


def row_label(method: str) -> str:
    """``greedy``, or ``+ method`` for a method applied on top of the block's model."""
    return method if method == GREEDY else f"+ {method}"


def by_block(entries: Iterable[tuple[str, str, Path]]) -> dict[str, list[SweepEntry]]:
    """The entries per block, blocks in first-seen order, each block's greedy run first (others keep their order)."""
    blocks: dict[str, list[SweepEntry]] = {}
    for entry in map(SweepEntry._make, entries):
        blocks.setdefault(entry.block, []).append(entry._replace(run_dir=Path(entry.run_dir)))
    return {block: sorted(runs, key=lambda e: e.method != GREEDY) for block, runs in blocks.items()}


def sweep_table(entries: Iterable[tuple[str, str, Path]]) -> pd.DataFrame:
    """The paper's Table 3 layout: per block the greedy row, then "+ method" rows; mean ± sample std over seeds
    (``results.summary.summarize`` of each run folder)."""
    rows = []
    for block, runs in by_block(entries).items():
        for run in runs:
            summary = summarize(ResultsStore(run.run_dir).frame())
            if summary.empty:
                continue
            rows.append({"block": block, "row": row_label(run.method), "run": run.run_dir.name,
                         "sim": sim_of(run.run_dir), **summary.iloc[0].to_dict()})
    return pd.DataFrame(rows)


def table_markdown(table: pd.DataFrame) -> str:
    tasks = ordered_tasks(c for c in table.columns if f"{c}_std" in table.columns and c != AVERAGE
                          and not c.startswith("any_step_"))
    labelled = mixed_sims(table["sim"])
    header = ["model", "method", *(["sim"] if labelled else []), "seeds", "episodes", *tasks, AVERAGE]
    lines = [*([f"warning: {MIXED_SIMS_WARNING}", ""] if labelled else []),
             "Success rate (%), final step, mean ± sample std over seeds", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    previous = None
    for _, row in table.iterrows():
        cells = [row["block"] if row["block"] != previous else "", row["row"], *([row["sim"]] if labelled else []),
                 str(row["seeds"]), str(row["episodes"])]
        cells += [format_cell(row[name], row[f"{name}_std"]) for name in [*tasks, AVERAGE]]
        lines.append("| " + " | ".join(cells) + " |")
        previous = row["block"]
    return "\n".join(lines)


def sweep_deltas(entries: Iterable[tuple[str, str, Path]]) -> list[tuple[str, str, pd.DataFrame]]:
    """(block, method, paired table) for every non-greedy run of a block that has a greedy run with episodes."""
    deltas = []
    for block, (first, *others) in by_block(entries).items():
        if first.method != GREEDY:
            continue
        try:
            baseline = load_run(first.run_dir)
        except AnalysisError:
            continue
        for run in others:
            try:
                other = load_run(run.run_dir)
                table, _, _ = paired_table(baseline, other)
            except AnalysisError:
                continue
            label = run.method if other.sim == baseline.sim else f"{run.method} [{other.sim} sim vs {baseline.sim} sim]"
            deltas.append((block, label, table))
    return deltas


def deltas_markdown(deltas: list[tuple[str, str, pd.DataFrame]]) -> str:
    sections = ["Each method against its block's greedy run, paired by (task, episode_id, seed); differences in "
                "percentage points with Newcombe's paired 95 % CI (as `python -m simpler_scale.compare`)."]
    for block, method, table in deltas:
        sections += ["", f"## {block}: {method} − greedy", "", differences_markdown(table)]
    if not deltas:
        sections += ["", "(no block has both a greedy run and another method with finished episodes)"]
    return "\n".join(sections)


def plot_table(entries: Iterable[tuple[str, str, Path]], path: Path) -> None:
    """Grouped bars per block: each run's success rate per task and over all its episodes, Wilson 95 % CIs."""
    blocks = {}
    for block, runs in by_block(entries).items():
        frames = [(run, ResultsStore(run.run_dir).frame()) for run in runs]
        frames = [(run, frame) for run, frame in frames if len(frame)]
        if frames:
            blocks[block] = frames
    with saved_figure(path, len(blocks) or 1, 1, figsize=(8, 3.6 * max(len(blocks), 1))) as axes:
        for axis, (block, frames) in zip(axes[:, 0], blocks.items(), strict=False):
            tasks = ordered_tasks(pd.concat([frame["task"] for _, frame in frames]).unique())
            labels = [*tasks, AVERAGE]
            grouped_bars(axis, labels, [
                success_bars(row_label(run.method), f"C{index}", [
                    frame["success"] if label == AVERAGE else frame.loc[frame["task"] == label, "success"]
                    for label in labels])
                for index, (run, frame) in enumerate(frames)])
            axis.set_ylim(0, 100)
            axis.set_ylabel("success (%), Wilson 95 % CI")
            axis.set_title(block)
            axis.legend(fontsize=8, ncol=min(len(frames), 6))


def write_sweep_outputs(entries: Iterable[tuple[str, str, Path]], out: Path) -> str:
    """Writes the sweep's ``table.md`` / ``table.csv``, ``deltas.md`` and ``table.png`` to ``out`` from the entries'
    run folders (write each run folder's own tables first); returns table.md's text."""
    entries = list(entries)
    out = Path(out)
    table = sweep_table(entries)
    markdown = table_markdown(table) if len(table) else "(no finished episodes yet)"
    (out / TABLE_MARKDOWN).write_text(markdown + "\n")
    table.to_csv(out / TABLE_CSV, index=False)
    (out / DELTAS_MARKDOWN).write_text(deltas_markdown(sweep_deltas(entries)) + "\n")
    plot_table(entries, out / TABLE_PNG)
    return markdown
