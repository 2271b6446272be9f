"""``python -m simpler_scale.sweep SWEEP.yaml``: a grid of runs (policy × checkpoint × method) as one resumable job.

Example:
    python -m simpler_scale.sweep configs/sweeps/smoke.yaml --out runs/sweeps/smoke
    python -m simpler_scale.sweep configs/sweeps/table3.yaml --executor ray --workers 4

Each (policy, checkpoint, method) gets the run folder ``DIR/<policy>_<checkpoint>_<method>/``, written exactly as
``python -m simpler_scale.run`` writes one (so ``compare`` reads it; re-running resumes, a changed config is refused).
All pending episodes share one queue, grouped by checkpoint so a worker loads each checkpoint once. At the end DIR
holds ``table.md`` / ``table.csv`` (the paper's Table 3 layout), ``deltas.md`` (each method against its block's
greedy, paired Newcombe 95 % intervals) and ``table.png``. Exit codes as ``run``: 0, 1 (a dead env worker, or an
episode's worker died more often than the retry bound allows; or a bug, with its traceback), 2 (a mistake in the
sweep file or the command line; one line ``error: ...`` naming the key), 130 (interrupted) and 143 (terminated);
finished episodes are kept.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from simpler_scale.analysis.sweep_tables import DELTAS_MARKDOWN, TABLE_MARKDOWN, TABLE_PNG, write_sweep_outputs
from simpler_scale.evaluation.cli import KEPT, ClaimedRuns, run_log_handler
from simpler_scale.evaluation.executors.queue import RunJob
from simpler_scale.evaluation.exits import EXIT_DONE, ArgumentParser, UsageError, run_command
from simpler_scale.evaluation.grid import PlannedRun, SweepFile, load_sweep, plan_runs
from simpler_scale.evaluation.run_folder import RUN_LOG
from simpler_scale.results.summary import write_tables

log = logging.getLogger("simpler_scale")


def _episode_log(job: RunJob) -> logging.Logger:
    """The run folder's own ``run.log``: the episode lines of that run, as ``run`` writes them."""
    episode_log = logging.getLogger(f"simpler_scale.sweep.{job.label}")
    episode_log.handlers.clear()
    episode_log.addHandler(run_log_handler(job.run_dir / RUN_LOG))
    episode_log.setLevel(logging.INFO)
    return episode_log  # propagates to the console handler of "simpler_scale"



def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = ArgumentParser(prog="python -m simpler_scale.sweep", description=__doc__.split("\n\n")[0],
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
    return run_command(lambda: _sweep(parse_args(argv)), KEPT)


def write_outputs(planned: list[PlannedRun], out: Path) -> str:
    """Each run folder's own tables, then the sweep's table.md/.csv, deltas.md and table.png; returns table.md."""
    for run in planned:
        if run.job.store.path.exists():
            write_tables(run.job.store)
    return write_sweep_outputs([(run.block, run.method, run.job.run_dir) for run in planned], out)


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
