"""Dispatches ``python -m simpler_scale.bench NAME [ARGS]`` to ``simpler_scale.bench.bench_NAME.main(ARGS)``.

The ``bench_`` prefix (as pytest's ``test_``) keeps a benchmark's module from sharing a name with the module it
measures (``bench_decoding`` measures ``core.decoding``).

Benchmarks measure side by side in one run and print ratios; they are not tests. The dispatch and every benchmark
end as every command does (``simpler_scale.evaluation.exits.run_command``): an unknown benchmark or a bad option is
one line ``error: ...`` and exit code 2."""

from __future__ import annotations

import ast
import importlib
import pkgutil
import sys
from pathlib import Path

import simpler_scale.bench as package
from simpler_scale.evaluation.exits import UsageError, run_command

HELP_FLAGS = ("-h", "--help")
PREFIX = "bench_"


def benchmarks() -> dict[str, str]:
    """Benchmark name → the first line of its module docstring."""
    names = sorted(m.name.removeprefix(PREFIX) for m in pkgutil.iter_modules(package.__path__)
                   if m.name.startswith(PREFIX))
    return {name: _summary(name) for name in names}


def _summary(name: str) -> str:
    """The docstring's first line, read from the source: listing must not import every benchmark's dependencies."""
    doc = ast.get_docstring(ast.parse((Path(package.__path__[0]) / f"{PREFIX}{name}.py").read_text(encoding="utf-8")))
    first_paragraph = " ".join(doc.split("\n\n")[0].split()) if doc else ""
    return first_paragraph.split(". ")[0].removesuffix(".")


def usage(names: dict[str, str]) -> str:
    width = max(map(len, names), default=0)
    listing = "\n".join(f"  {name:<{width}}  {summary}" for name, summary in names.items())
    return (f"usage: python -m simpler_scale.bench NAME [ARGS]   (python -m simpler_scale.bench NAME --help for a "
            f"benchmark's options)\n\nbenchmarks:\n{listing}")


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda: _dispatch(sys.argv[1:] if argv is None else argv))


def _dispatch(argv: list[str]) -> int | None:
    names = benchmarks()
    if not argv or argv[0] in HELP_FLAGS:
        print(usage(names))
        return 0
    if argv[0] not in names:
        raise UsageError(f"unknown benchmark {argv[0]!r}; choose from {', '.join(names)}")
    return importlib.import_module(f"{package.__name__}.{PREFIX}{argv[0]}").main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
