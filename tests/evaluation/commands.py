"""Helpers for tests that run a command (``run``, ``sweep``) as a real subprocess and signal it mid-run."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path


def start(module: str, *args: str) -> subprocess.Popen:
    """``python -m <module> ARGS`` in the background, its output captured as text."""
    return subprocess.Popen([sys.executable, "-m", module, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def rows(path: Path) -> list[dict]:
    """The complete rows of an ``episodes.jsonl`` (none while it does not exist)."""
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]


def wait_for(predicate, process: subprocess.Popen, seconds: float = 300) -> None:
    deadline = time.monotonic() + seconds
    while not predicate() and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.2)
    assert predicate(), process.communicate()


def signal_after_first_episode(process: subprocess.Popen, episodes: Path, signum: int) -> str:
    """Sends ``signum`` once ``episodes`` (an ``episodes.jsonl``) holds a finished episode; returns the stderr."""
    wait_for(lambda: len(rows(episodes)) >= 1, process)
    process.send_signal(signum)
    _, stderr = process.communicate(timeout=300)
    return stderr
