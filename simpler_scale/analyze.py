"""Uncertainty analysis of runs: ``python -m simpler_scale.analyze RUN [RUN ...] [--out DIR]``.

Reads only each run folder's Parquet tables (``episodes.parquet`` and ``steps.parquet``) and reports, per run (one
run folder = one policy/checkpoint/method), what ``simpler_scale.analysis.calibration`` computes: success rate by
episode-average p_max in quantile bins (deciles once there are ``--min-per-bin`` episodes per bin) with Wilson 95 %
CIs; the AUROC of ``u_mean``, ``u_max`` and ``1 − p_max_mean`` for predicting failure, per task and over all tasks,
with a stratified bootstrap 95 % CI (``--bootstrap`` resamples from ``--seed``); mean u_t and γ_t per control step
for successful vs failed episodes; and, with several runs, one comparison row per run.

Writes ``analysis.md``, ``analysis.csv`` (the tables stacked in long form under a ``section`` column) and
``success_by_pmax.png``, ``auroc.png``, ``uncertainty_over_time.png`` to ``--out`` (default: an ``analysis`` folder in
the first run); prints the key numbers and where the files went. Exit code 2 with one line ``error: ...`` for a bad
flag, a folder that is not a finished run, a run without ``steps.parquet``, or an output folder that cannot be
written; the other codes as every command's (``simpler_scale.evaluation.exits``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from simpler_scale.analysis.calibration import FIGURES, analyze, key_numbers
from simpler_scale.evaluation.exits import EXIT_DONE, ArgumentParser, UsageError, run_command


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda: _analyze(argv))


def _analyze(argv: list[str] | None) -> int:
    parser = ArgumentParser(prog="python -m simpler_scale.analyze", description=__doc__.split("\n")[0])
    parser.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN", help="run folders (one method each)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: RUN[0]/analysis)")
    parser.add_argument("--bootstrap", type=int, default=1000, metavar="N", help="bootstrap resamples (default 1000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap (default 0)")
    parser.add_argument("--bins", type=int, default=10, help="most p_max bins (default 10: deciles)")
    parser.add_argument("--min-per-bin", type=int, default=10, help="fewest episodes per p_max bin on average")
    args = parser.parse_args(argv)
    for name in ("bootstrap", "bins", "min_per_bin"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    analysis = analyze(args.run_dirs, args.out, resamples=args.bootstrap, seed=args.seed,
                       max_bins=args.bins, min_per_bin=args.min_per_bin)
    print(key_numbers(analysis))
    print(f"wrote analysis.md, analysis.csv, {', '.join(FIGURES)} to {analysis.out}")
    return EXIT_DONE


if __name__ == "__main__":
    sys.exit(main())
