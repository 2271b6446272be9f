"""``python -m simpler_scale.sweep SWEEP.yaml``: a grid of runs (policy × checkpoint × method) as one resumable job.

Example:
    python -m simpler_scale.sweep configs/sweeps/smoke.yaml --out runs/sweeps/smoke
    python -m simpler_scale.sweep configs/sweeps/table3.yaml --executor ray --workers 4

Each (policy, checkpoint, method) gets the run folder ``DIR/<policy>_<checkpoint>_<method>/``, written exactly as
``python -m simpler_scale.run`` writes one (so ``compare`` reads it; re-running resumes, a changed config is refused).
All pending episodes share one queue, grouped by checkpoint so a worker loads each checkpoint once. At the end DIR
holds ``table.md`` / ``table.csv`` (the paper's Table 3 layout), ``deltas.md`` (each method against its block's
greedy, paired Newcombe 95 % intervals) and ``table.png``. Exit codes as ``run``: 0, 1 (a dead env worker, or an
episode's worker died more often than the retry bound allows), 2 (a mistake in the sweep file or the command line;
one message naming the key), 130 (interrupted) and 143 (terminated); finished episodes are kept.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import pandas as pd

from simpler_scale.evaluation.cli import EXIT_DONE, ClaimedRuns, UsageError, run_command
from simpler_scale.evaluation.executors.queue import RunJob
from simpler_scale.evaluation.grid import PlannedRun, SweepFile, load_sweep, plan_runs
from simpler_scale.evaluation.run_folder import RUN_LOG
from simpler_scale.results.summary import write_tables

log = logging.getLogger("simpler_scale")

GREEDY = "greedy"
TABLE_MARKDOWN, TABLE_CSV, TABLE_PNG, DELTAS_MARKDOWN = "table.md", "table.csv", "table.png", "deltas.md"


def _episode_log(job: RunJob) -> logging.Logger:
    """The run folder's own ``run.log``: the episode lines of that run, as ``run`` writes them."""
    episode_log = logging.getLogger(f"simpler_scale.sweep.{job.label}")
    episode_log.handlers.clear()
    handler = logging.FileHandler(job.run_dir / RUN_LOG)
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s"))
    episode_log.addHandler(handler)
    episode_log.setLevel(logging.INFO)
    return episode_log  # propagates to the console handler of "simpler_scale"


# --- Outputs -----------------------------------------------------------------------------------------------------


def sweep_table(planned: list[PlannedRun]) -> pd.DataFrame:
    """The paper's Table 3 layout: per block the greedy row, then "+ method" rows; mean ± sample std over seeds
    (``results.summarize`` of each run folder)."""
    from simpler_scale.results.summary import summarize

    rows = []
    for block in dict.fromkeys(p.block for p in planned):
        runs = sorted((p for p in planned if p.block == block), key=lambda p: p.method != GREEDY)
        for run in runs:
            summary = summarize(run.job.store.frame())
            if summary.empty:
                continue
            row = summary.iloc[0].to_dict()
            rows.append({"block": block, "row": run.method if run.method == GREEDY else f"+ {run.method}",
                         "run": run.job.label, **row})
    return pd.DataFrame(rows)


def table_markdown(table: pd.DataFrame) -> str:
    from simpler_scale.results.summary import AVERAGE, format_cell, ordered_tasks

    tasks = ordered_tasks(c for c in table.columns if f"{c}_std" in table.columns and c != AVERAGE
                          and not c.startswith("any_step_"))
    header = ["model", "method", "seeds", "episodes", *tasks, AVERAGE]
    lines = ["Success rate (%), final step, mean ± sample std over seeds", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    previous = None
    for _, row in table.iterrows():
        cells = [row["block"] if row["block"] != previous else "", row["row"], str(row["seeds"]),
                 str(row["episodes"])]
        cells += [format_cell(row[name], row[f"{name}_std"]) for name in [*tasks, AVERAGE]]
        lines.append("| " + " | ".join(cells) + " |")
        previous = row["block"]
    return "\n".join(lines)


def sweep_deltas(planned: list[PlannedRun]) -> list[tuple[str, str, pd.DataFrame]]:
    """(block, method, paired table) for every non-greedy run of a block that has a greedy run with episodes."""
    from simpler_scale.compare import CompareError, load_run, paired_table

    deltas = []
    for block in dict.fromkeys(p.block for p in planned):
        runs = [p for p in planned if p.block == block]
        greedy = next((p for p in runs if p.method == GREEDY), None)
        if greedy is None:
            continue
        try:
            baseline = load_run(greedy.job.run_dir)
        except CompareError:
            continue
        for run in runs:
            if run is greedy:
                continue
            try:
                table, _, _ = paired_table(baseline, load_run(run.job.run_dir))
            except CompareError:
                continue
            deltas.append((block, run.method, table))
    return deltas


def deltas_markdown(deltas: list[tuple[str, str, pd.DataFrame]]) -> str:
    from simpler_scale.compare import differences_markdown

    sections = ["Each method against its block's greedy run, paired by (task, episode_id, seed); differences in "
                "percentage points with Newcombe's paired 95 % CI (as `python -m simpler_scale.compare`)."]
    for block, method, table in deltas:
        sections += ["", f"## {block}: {method} − greedy", "", differences_markdown(table)]
    if not deltas:
        sections += ["", "(no block has both a greedy run and another method with finished episodes)"]
    return "\n".join(sections)


def plot_table(planned: list[PlannedRun], path: Path) -> None:
    """Grouped bars per block: each run's success rate per task and over all its episodes, Wilson 95 % CIs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from simpler_scale.compare import success_rates
    from simpler_scale.results.summary import AVERAGE, ordered_tasks

    frames = {id(p): p.job.store.frame() for p in planned}
    blocks = [b for b in dict.fromkeys(p.block for p in planned) if any(len(frames[id(p)]) for p in planned
                                                                         if p.block == b)]
    figure, axes = plt.subplots(len(blocks) or 1, 1, figsize=(8, 3.6 * max(len(blocks), 1)), squeeze=False)
    for axis, block in zip(axes[:, 0], blocks, strict=False):
        runs = sorted((p for p in planned if p.block == block and len(frames[id(p)])),
                      key=lambda p: p.method != GREEDY)
        tasks = ordered_tasks(pd.concat([frames[id(p)]["task"] for p in runs]).unique())
        labels, width = [*tasks, AVERAGE], 0.8 / len(runs)
        for index, run in enumerate(runs):
            frame = frames[id(run)]
            rates, errors = success_rates([frame["success"] if label == AVERAGE
                                           else frame.loc[frame["task"] == label, "success"] for label in labels])
            positions = [t + (index - (len(runs) - 1) / 2) * width for t in range(len(labels))]
            axis.bar(positions, rates, width, yerr=errors, capsize=3, color=f"C{index}",
                     label=run.method if run.method == GREEDY else f"+ {run.method}")
        axis.set_xticks(range(len(labels)), labels)
        axis.set_ylim(0, 100)
        axis.set_ylabel("success (%), Wilson 95 % CI")
        axis.set_title(block)
        axis.legend(fontsize=8, ncol=min(len(runs), 6))
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def write_outputs(planned: list[PlannedRun], out: Path) -> str:
    """Each run folder's own tables, then the sweep's table.md/.csv, deltas.md and table.png; returns table.md."""
    for run in planned:
        if run.job.store.path.exists():
            write_tables(run.job.store)
    table = sweep_table(planned)
    markdown = table_markdown(table) if len(table) else "(no finished episodes yet)"
    (out / TABLE_MARKDOWN).write_text(markdown + "\n")
    table.to_csv(out / TABLE_CSV, index=False)
    (out / DELTAS_MARKDOWN).write_text(deltas_markdown(sweep_deltas(planned)) + "\n")
    plot_table(planned, out / TABLE_PNG)
    return markdown


# --- Command line ------------------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m simpler_scale.sweep", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep", type=Path, metavar="SWEEP.yaml", help="the sweep file (see configs/sweeps/)")
    parser.add_argument("--out", type=Path, help="sweep folder (default runs/sweeps/<name>)")
    parser.add_argument("--executor", choices=["local", "ray"], default="local", help="where episodes run")
    parser.add_argument("--workers", type=int, default=1, help="Ray workers (one policy replica each)")
    parser.add_argument("--ray-address", help="join this Ray cluster (default: start a local one for the sweep)")
    parser.add_argument("--batch-size", type=int, default=1, help="episodes a worker plays in lock-step")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (log lines only)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    return run_command(lambda: _sweep(args))


def _sweep(args: argparse.Namespace) -> int:
    for flag in ("workers", "batch_size"):
        if getattr(args, flag) < 1:
            raise UsageError(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}")
    sweep = load_sweep(args.sweep)
    out = args.out or Path("runs") / "sweeps" / sweep.name
    planned = plan_runs(sweep, out)
    jobs = [p.job for p in planned]
    with ClaimedRuns(jobs, executor=args.executor, workers=args.workers, batch_size=args.batch_size,
                     ray_address=args.ray_address, progress=not args.no_progress) as runs:
        _announce(args, sweep, jobs)
        for job in jobs:
            job.episode_log = _episode_log(job)
        runs.play(description=f"sweep {sweep.name}")
        print(write_outputs(planned, out))
        log.info("sweep results: %s (%s, %s, %s)", out, TABLE_MARKDOWN, DELTAS_MARKDOWN, TABLE_PNG)
    return EXIT_DONE


def _announce(args: argparse.Namespace, sweep: SweepFile, jobs: list[RunJob]) -> None:
    pending = sum(len(job.pending()) for job in jobs)
    total = sum(len(job.specs) for job in jobs)
    print(f"sweep {sweep.name}: {len(jobs)} runs, {pending} episodes to play ({total - pending} of {total} "
          f"already done) with {args.executor} executor, {args.workers} worker(s), batch size {args.batch_size}",
          file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
