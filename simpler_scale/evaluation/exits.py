"""The exit codes, the one-line error and the interruptions every command ends with; dependency-free, so the
analysis commands (``compare``, ``analyze``) share them without importing the evaluation stack.

0 done; 1 a failure that kept the finished episodes (a dead env worker, an episode whose worker died more often
than the retry bound allows); 2 a user mistake, reported as one line ``error: ...`` and never a traceback;
130 interrupted (Ctrl-C); 143 terminated (SIGTERM, what schedulers send).
"""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Iterator

EXIT_DONE, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED, EXIT_TERMINATED = 0, 1, 2, 130, 143


def error_line(error: BaseException) -> str:
    """``error: <message>`` on one line (the message's line breaks and runs of spaces collapsed)."""
    return f"error: {' '.join(str(error).split())}"


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be so both stop a command the same way."""


def interrupted(interruption: KeyboardInterrupt, what_stays: str) -> int:
    """Says on stderr how the command stopped and ``what_stays``; returns the exit code (143 SIGTERM, 130 Ctrl-C)."""
    terminated = isinstance(interruption, Terminated)
    print(f"{'terminated' if terminated else 'interrupted'}: {what_stays}", file=sys.stderr)
    return EXIT_TERMINATED if terminated else EXIT_INTERRUPTED


def _interruption(signum: int) -> KeyboardInterrupt:
    return Terminated(signal.Signals(signum).name) if signum == signal.SIGTERM else KeyboardInterrupt()


@contextlib.contextmanager
def signals_as_interruptions() -> Iterator[None]:
    """Within: Ctrl-C raises ``KeyboardInterrupt`` and SIGTERM ``Terminated``, and whatever exception then leaves
    leaves as that interruption. A handler raises in whichever Python code runs, which may be a callback inside a C
    extension that swallows it and raises its own error instead (pybind11 converting a torch tensor for SAPIEN's
    IK reports ``TypeError: incompatible function arguments``); the signal is recorded, so it is still what ends the
    command. A signal that the process ignores (a background job's SIGINT) stays ignored."""
    received: list[int] = []

    def handler(signum: int, _frame) -> None:
        received.append(signum)
        raise _interruption(signum)

    previous = {signum: signal.getsignal(signum) for signum in (signal.SIGINT, signal.SIGTERM)}
    for signum, before in previous.items():
        if before != signal.SIG_IGN:
            signal.signal(signum, handler)
    try:
        yield
    except Exception as error:
        if not received:
            raise
        raise _interruption(received[0]) from error
    finally:
        for signum, before in previous.items():
            signal.signal(signum, before if before is not None else signal.SIG_DFL)
