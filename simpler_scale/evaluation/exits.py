"""The one way every command ends: ``run_command`` runs a command's body (its argument parsing included) and maps
how it ended to an exit code and at most one line on stderr. Every entry point (``run``, ``sweep``, ``compare``,
``analyze``, ``convert``, ``train``, ``demos``, ``bench`` and each benchmark) goes through it and parses with this
module's ``ArgumentParser``. It imports the standard library and ``simpler_scale.core.errors`` only, so the analysis
commands share it without importing torch or the evaluation stack.

    0    done
    1    a ``RunFailure`` (a dead env worker, an episode whose worker died more often than the retry bound allows):
         ``error: <message>; <what stays>``; or a bug: its traceback
    2    a ``UserError``, a bad flag included: ``error: <message>`` on one line, never a traceback
    130  interrupted (Ctrl-C): ``interrupted: <what stays>``
    143  terminated (SIGTERM, what schedulers send): ``terminated: <what stays>``

``--help`` prints the usage and exits 0.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import traceback
from collections.abc import Callable, Iterator
from typing import NoReturn

from simpler_scale.core.errors import RunFailure, UserError

EXIT_DONE, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED, EXIT_TERMINATED = 0, 1, 2, 130, 143

log = logging.getLogger("simpler_scale")


class UsageError(UserError):
    """A mistake in the command line (a flag argparse refused, or one whose value the command refuses)."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser whose refusals (an unknown flag, a missing argument, a bad choice or value) raise
    ``UsageError``, so they end as every user mistake does: one line, exit code 2 (argparse's own ``error`` prints
    the usage and the message on two lines). Its subparsers are of this class too."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message}; see {self.prog} --help")


def error_line(error: BaseException) -> str:
    """``error: <message>`` on one line (the message's line breaks and runs of spaces collapsed)."""
    return f"error: {' '.join(str(error).split())}"


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be so both stop a command the same way."""


NOT_FINISHED = "the command did not finish"
"""What a command that keeps nothing of an unfinished run says it keeps."""


def interrupted(interruption: KeyboardInterrupt, what_stays: str = NOT_FINISHED) -> int:
    """Says on stderr how the command stopped and ``what_stays``; returns the exit code (143 SIGTERM, 130 Ctrl-C)."""
    terminated = isinstance(interruption, Terminated)
    print(f"{'terminated' if terminated else 'interrupted'}: {what_stays}", file=sys.stderr)
    return EXIT_TERMINATED if terminated else EXIT_INTERRUPTED


def run_command(body: Callable[[], int | None], what_stays: str = NOT_FINISHED) -> int:
    """Runs a command's ``body`` with its signals as interruptions and returns its exit code (None counts as done),
    or how it ended (see the module docstring). ``what_stays``: what an interrupted or failed run keeps and how to go
    on, e.g. "finished episodes are saved; re-run the same command to resume". A failure's line goes to the
    ``simpler_scale`` log, so a run folder's ``run.log`` records it too; every other line to stderr."""
    try:
        with signals_as_interruptions():
            code = body()
    except UserError as error:
        print(error_line(error), file=sys.stderr)
        return EXIT_USAGE
    except RunFailure as error:
        log.error("%s; %s", error_line(error), what_stays)
        return EXIT_FAILED
    except KeyboardInterrupt as interruption:
        return interrupted(interruption, what_stays)
    except Exception:  # a bug: its traceback, for the report
        traceback.print_exc()
        return EXIT_FAILED
    return EXIT_DONE if code is None else code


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
