"""Convert a checkpoint to this project's JAX-free layout: ``python -m simpler_scale.convert openpi SRC OUT
[--preset NAME] [--tokenizer PATH|HUB_ID]``.

``openpi``: SRC is an openpi π0-FAST checkpoint folder, its step folder or a Hub id; OUT becomes a LeRobot
``pi0_fast`` folder (``policies.pi0fast.conversion``) that ``--policy pi0fast --checkpoint OUT`` loads without the
``openpi`` extra. ``--preset`` names the policy I/O (``policies.pi0fast.presets``, default ``bridge``);
``--tokenizer`` the PaliGemma text tokenizer (default: the preset's, tokenizer files only from the Hub). Exit code 2
with one line ``error: ...`` for a bad flag, a checkpoint that cannot be used or an OUT that cannot be written; the
other codes as every command's (``simpler_scale.evaluation.exits``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from policies.pi0fast.conversion import convert_openpi
from policies.pi0fast.presets import DEFAULT_PRESET, PRESETS
from simpler_scale.evaluation.exits import EXIT_DONE, ArgumentParser, run_command


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda: _convert(argv))


def _convert(argv: list[str] | None) -> int:
    parser = ArgumentParser(prog="python -m simpler_scale.convert", description=__doc__.split("\n")[0])
    kinds = parser.add_subparsers(dest="kind", required=True)
    openpi = kinds.add_parser("openpi", help="an openpi (JAX/orbax) π0-FAST checkpoint → a LeRobot pi0_fast folder")
    openpi.add_argument("source", metavar="SRC", help="checkpoint folder, its step folder, or a Hub id")
    openpi.add_argument("out", metavar="OUT", type=Path, help="the new folder")
    openpi.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS), help="the policy I/O")
    openpi.add_argument("--tokenizer", default=None, metavar="PATH|HUB_ID", help="the PaliGemma text tokenizer")
    args = parser.parse_args(argv)
    out = convert_openpi(args.source, args.out, args.preset, args.tokenizer)
    print(f"wrote {out}", file=sys.stderr)
    return EXIT_DONE


if __name__ == "__main__":
    sys.exit(main())
