"""``python -m simpler_scale.bench``: lists the benchmarks on --help (exit 0), names them for an unknown one (exit 2)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from simpler_scale.bench.__main__ import benchmarks


def bench(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "simpler_scale.bench", *args], capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("args", [(), ("--help",), ("-h",)])
def test_help_lists_every_benchmark_with_its_purpose(args):
    result = bench(*args)
    assert result.returncode == 0, result.stderr
    names = benchmarks()
    assert "bridge_envs" in names and "recording" in names
    for name, summary in names.items():
        assert summary and f"  {name}" in result.stdout and summary in result.stdout


def test_an_unknown_benchmark_names_the_ones_that_exist():
    result = bench("nosuch")
    assert result.returncode == 2
    assert result.stderr.strip() == f"error: unknown benchmark 'nosuch'; choose from {', '.join(benchmarks())}"
