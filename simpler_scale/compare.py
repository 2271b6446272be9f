"""Compare runs: ``python -m simpler_scale.compare RUN_DIR [RUN_DIR ...] [--out DIR]``.

Prints each run's summary row side by side, then for every run against the first (the baseline) the difference in
success rate per task and over all matched episodes, with a 95 % confidence interval: episodes are paired by (task,
episode_id, seed) and the interval is Newcombe's for paired proportions (see ``simpler_scale.analysis.paired`` and
``simpler_scale.analysis.stats``). Episodes present in only one of the two runs are counted, reported and left out;
a run with no episode in common with the baseline, or runs covering different task sets, get a warning.

Writes ``compare.md`` (the tables), ``compare.csv`` (the differences) and ``compare.png`` (success rates per task
with Wilson 95 % intervals, and the paired differences with their intervals) to ``--out`` (default: a ``compare``
folder in the baseline run), and says on stderr where. Exit code 2 with one line ``error: ...`` for a bad flag, for
folders without results and for an ``--out`` that cannot be a folder (an existing file, a read-only parent); the
other codes as every command's (``simpler_scale.evaluation.exits``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from simpler_scale.analysis.paired import COMPARE_FILES, compare
from simpler_scale.evaluation.exits import EXIT_DONE, ArgumentParser, run_command


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda: _compare(argv))


def _compare(argv: list[str] | None) -> int:
    parser = ArgumentParser(prog="python -m simpler_scale.compare", description=__doc__.split("\n")[0])
    parser.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR", help="run folders; the first is the "
                        "baseline")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: RUN_DIR[0]/compare)")
    args = parser.parse_args(argv)
    report = compare(args.run_dirs, args.out, warn=lambda message: print(f"warning: {message}", file=sys.stderr))
    print(report)
    out = args.out if args.out is not None else args.run_dirs[0] / "compare"
    markdown, csv, png = (out / name for name in COMPARE_FILES)
    print(f"wrote {markdown}, {csv} and {png}", file=sys.stderr)
    return EXIT_DONE


if __name__ == "__main__":
    sys.exit(main())
