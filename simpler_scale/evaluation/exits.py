"""The exit codes and the one-line error every command ends with; dependency-free, so the analysis commands
(``compare``, ``analyze``) share them without importing the evaluation stack.

0 done; 1 a failure that kept the finished episodes (a dead env worker, an episode whose worker died more often
than the retry bound allows); 2 a user mistake, reported as one line ``error: ...`` and never a traceback;
130 interrupted (Ctrl-C); 143 terminated (SIGTERM, what schedulers send).
"""

from __future__ import annotations

EXIT_DONE, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED, EXIT_TERMINATED = 0, 1, 2, 130, 143


def error_line(error: BaseException) -> str:
    """``error: <message>`` on one line (the message's line breaks and runs of spaces collapsed)."""
    return f"error: {' '.join(str(error).split())}"
