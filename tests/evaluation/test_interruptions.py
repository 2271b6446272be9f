"""A signal ends a command as that signal, even when its handler ran inside a C extension that swallowed the
interruption and raised its own error: CI once saw a SIGTERM land while pybind11 converted a torch tensor for
SAPIEN's IK, and the run ended in ``TypeError: incompatible function arguments`` with a traceback and exit code 1."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest
import sapien

from simpler_scale.evaluation.exits import (
    EXIT_INTERRUPTED,
    EXIT_TERMINATED,
    Terminated,
    run_command,
    signals_as_interruptions,
)


class SignalledWhileConverted:
    """A position that sends ``signum`` to this process while pybind11 converts it (its ``__array__`` runs Python
    code, where the handler raises; pybind11 turns the failed conversion into a TypeError)."""

    def __init__(self, signum: int):
        self.signum = signum

    def __array__(self, dtype=None, copy=None):
        os.kill(os.getpid(), self.signum)
        return np.zeros(3, dtype=np.float32)


def test_sapien_alone_turns_the_interruption_into_a_type_error():
    """What the fix is for: with a plain raising handler the signal is lost in pybind11's TypeError."""
    def handler(_signum, _frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        with pytest.raises(TypeError, match="incompatible constructor arguments"):
            sapien.Pose(p=SignalledWhileConverted(signal.SIGTERM))
    finally:
        signal.signal(signal.SIGTERM, previous)


@pytest.mark.parametrize(("signum", "interruption"), [(signal.SIGTERM, Terminated), (signal.SIGINT, KeyboardInterrupt)])
def test_a_signal_inside_sapiens_conversion_leaves_as_the_signal(signum, interruption):
    with pytest.raises(interruption) as raised, signals_as_interruptions():
        sapien.Pose(p=SignalledWhileConverted(signum))
    assert isinstance(raised.value.__cause__, TypeError)
    assert (raised.type is Terminated) == (signum == signal.SIGTERM)


@pytest.mark.parametrize(("signum", "code", "line"), [(signal.SIGTERM, EXIT_TERMINATED, "terminated: "),
                                                      (signal.SIGINT, EXIT_INTERRUPTED, "interrupted: ")])
def test_the_command_ends_with_the_signals_code_and_one_line(signum, code, line, capsys):
    def body() -> int:
        sapien.Pose(p=SignalledWhileConverted(signum))
        return 0

    assert run_command(body) == code
    stderr = capsys.readouterr().err
    assert stderr.startswith(line) and stderr.count("\n") == 1 and "Traceback" not in stderr


def test_without_a_signal_an_error_is_left_as_it_is():
    with pytest.raises(TypeError, match="incompatible constructor arguments"), signals_as_interruptions():
        sapien.Pose(p="not a position")


def test_the_handlers_are_restored_and_an_ignored_signal_stays_ignored():
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with signals_as_interruptions():
            assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN  # a background job's Ctrl-C is not ours
            os.kill(os.getpid(), signal.SIGINT)  # ignored: nothing is raised
            assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, signal.SIG_IGN)
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # as conftest leaves it
    finally:
        signal.signal(signal.SIGINT, previous)
