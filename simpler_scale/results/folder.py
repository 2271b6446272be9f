"""The files of a run folder and the one way they are written durably.

Every file a run folder holds is either appended line by line (``episodes.jsonl``, see ``results.episodes``) or
replaced whole by ``write_atomically``: a unique temp file in the same folder, fsync, ``os.replace``. A reader therefore
sees the old or the new file, never a torn one, whatever moment a crash picks.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from pathlib import Path

from simpler_scale.core.errors import UserError  # also the base of analysis's errors: analysis reads results only

EPISODES_FILE = "episodes.jsonl"
PARQUET_FILE = "episodes.parquet"
SUMMARY_MARKDOWN = "summary.md"
SUMMARY_CSV = "summary.csv"
STEPS_FOLDER = "steps.parquet"
CONFIG_FILE = "config.yaml"  # the resolved configuration, written by the evaluation's claim
PROBE_FILE = ".simpler-scale-write-test"


class FolderError(UserError, ValueError):
    """An output folder that cannot be used (exit code 2); the message names it and what to do."""


def prepare_folder(out: Path) -> Path:
    """Creates ``out`` (and parents) and proves it writable by creating a file in it, or explains in one line why it
    cannot hold the command's output (a file in the way, a parent that cannot be created, no write permission)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FolderError(f"--out {out} is a file, not a folder; choose another --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise FolderError(f"--out {out} cannot be created ({error.strerror or error}); choose another --out") from None
    probe = out / PROBE_FILE
    try:
        probe.touch()
        probe.unlink()
    except OSError as error:
        raise FolderError(f"--out {out} is not writable ({error.strerror or error}); choose another --out") from None
    return out


def write_atomically(path: Path, write: Callable[[Path], None]) -> None:
    """Writes via ``write(temp_path)`` in the same folder, fsyncs, then renames over ``path``.

    The temp name is unique per process and thread; it is created by ``write`` itself, so the file gets the usual
    permissions (mkstemp's would be 0600)."""
    temp_path = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        write(temp_path)
        with open(temp_path, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(temp_path, path)
    finally:
        temp_path.unlink(missing_ok=True)


def fsync_folder(folder: Path) -> None:
    """Makes the folder's entries (a created or renamed file) durable."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
