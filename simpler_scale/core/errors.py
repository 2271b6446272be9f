"""The two kinds of error a command reports in one line, without a traceback; every layer's own error classes
subclass one of them, so the one way a command ends (``simpler_scale.evaluation.exits.run_command``) needs to know
no other class.

- ``UserError``: a user's mistake (a flag, a setting, a config or sweep file, a checkpoint, a method, a folder, a
  task list, the assets, a missing Vulkan driver): exit code 2, ``error: <message>``. A class that code catches as
  ``ValueError`` (or ``RuntimeError``, ``FileNotFoundError``) keeps that as its second base.
- ``RunFailure``: a run that could not finish though its input is right (a dead env worker, an episode whose worker
  died more often than the retry bound allows): exit code 1, its line followed by what the command keeps.

Anything else that escapes a command is a bug: its traceback, exit code 1. Dependency-free, so every layer may
import it (``analysis`` through ``simpler_scale.results.folder``, the one layer it reads).
"""

from __future__ import annotations


class UserError(Exception):
    """A user's mistake, told in one line that names the culprit and what is allowed: exit code 2."""


class RunFailure(Exception):
    """A run that could not finish though its input is right; what it finished is kept: exit code 1."""
