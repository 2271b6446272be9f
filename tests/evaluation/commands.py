"""Helpers for tests that start a process (``run``, ``sweep``, a Ray worker) and act once it has done something.

Every wait is for an observable event (a file, a row, a pid) and is bounded for a loaded two-core machine: an
episode that takes 15 s alone takes about three times that beside other work."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

WAIT_SECONDS = 600.0
"""The bound on every wait for a child's event or exit: minutes beyond what a loaded machine needs."""

SHORT_EPISODE = 20
"""``env.max_steps`` of a test whose property needs no full episode (rows equal across batch sizes or executors,
exactly-once steps, what a signal keeps): the same comparisons over a third of SIMPLER's 60 steps."""

EXPERT_EPISODE = 40
"""``env.max_steps`` of a shortened test that needs the scripted expert's successes (it succeeds within ~30 steps)."""


def start(module: str, *args: str) -> subprocess.Popen:
    """``python -m <module> ARGS`` in the background, its output captured as text."""
    return subprocess.Popen([sys.executable, "-m", module, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def assert_refuses_an_asset_dir_without_the_assets(module: str, *args: str, empty: Path) -> None:
    """``python -m <module> ARGS`` with ``MS_ASSET_DIR`` at the existing folder ``empty``: a user's mistake, so exit
    code 2 and one error line naming it, no traceback."""
    empty.mkdir()
    result = subprocess.run([sys.executable, "-m", module, *args], env={**os.environ, "MS_ASSET_DIR": str(empty)},
                            capture_output=True, text=True, timeout=WAIT_SECONDS)
    assert result.returncode == 2, result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and f"MS_ASSET_DIR={empty} lacks" in errors[0], result.stderr
    assert "Traceback" not in result.stderr


def rows(path: Path) -> list[dict]:
    """The complete rows of an ``episodes.jsonl`` (none while it does not exist)."""
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]


def wait_for(what: str, predicate, process: subprocess.Popen | None = None, seconds: float = WAIT_SECONDS) -> None:
    """Polls ``predicate`` until it holds; fails naming ``what`` it waited for when ``process`` ended first or
    ``seconds`` passed (then ``process`` is killed), with the process's stderr."""
    deadline = time.monotonic() + seconds
    while not predicate():
        ended = process is not None and process.poll() is not None
        if ended or time.monotonic() > deadline:
            if predicate():
                return
            cause = f"the process ended first (exit code {process.returncode})" if ended else f"{seconds:g} s passed"
            if process is not None and not ended:
                process.kill()
            stderr = process.communicate()[1] if process is not None else ""
            raise AssertionError("\n".join(filter(None, [f"waited for {what}, but {cause}", stderr])))
        time.sleep(0.2)


def signal_after_first_episode(process: subprocess.Popen, episodes: Path, signum: int) -> str:
    """Sends ``signum`` once ``episodes`` (an ``episodes.jsonl``) holds a finished episode; returns the stderr."""
    wait_for(f"a finished episode in {episodes}", lambda: len(rows(episodes)) >= 1, process)
    process.send_signal(signum)
    _, stderr = process.communicate(timeout=WAIT_SECONDS)
    return stderr
