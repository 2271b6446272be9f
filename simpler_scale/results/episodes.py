"""The episode table of a run folder: an append-only, crash-safe store of one row per finished episode.

``episodes.jsonl`` holds one JSON object per finished episode. Each append is a single ``write`` of one complete line
followed by ``fsync``, and returns only then, so a kill -9 at any moment leaves every earlier episode intact and at
most a torn tail (part of the row being written, without its newline). Readers ignore a tail without a newline: that
episode never finished, and a resumed run redoes it; the next append cuts the torn tail away, so the file stays one
complete row per line (a line that still does not parse, e.g. after disk corruption, is skipped and counted). The
derived tables (``episodes.parquet``, ``summary.md``, ``summary.csv``) are rewritten whole from the JSONL, each
atomically (``results.folder.write_atomically``) by ``results.summary.write_tables``.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa

from simpler_scale.results.folder import EPISODES_FILE, fsync_folder

log = logging.getLogger(__name__)


COLUMN_TYPES: dict[str, pa.DataType] = {
    "policy": pa.string(), "checkpoint": pa.string(), "method": pa.string(), "config_hash": pa.string(),
    "task": pa.string(), "episode_id": pa.int64(), "seed": pa.int64(), "success": pa.bool_(),
    "first_success_step": pa.int64(), "any_grasped": pa.bool_(), "any_consecutive_grasp": pa.bool_(),
    "steps": pa.int64(), "model_calls": pa.int64(), "u_mean": pa.float64(), "u_max": pa.float64(),
    "gamma_mean": pa.float64(), "p_max_mean": pa.float64(), "decode_failures": pa.int64(), "sim_seconds": pa.float64(),
    "policy_seconds": pa.float64(), "record_seconds": pa.float64(), "asset_source": pa.string(),
    "finished_at": pa.string(),
}
"""The declared Parquet type of every row column, whatever the data: every column is nullable, so a run without a
success (``first_success_step`` all null) or without uncertainties (the scripted expert) has the same schema as any
other, and ``pd.read_parquet([run_a, run_b])`` reads runs of different policies together."""
ROW_COLUMNS = tuple(COLUMN_TYPES)
GROUP_COLUMNS = ("policy", "checkpoint", "method")
EPISODE_KEY = ("task", "episode_id", "seed")


def _plain(value: Any) -> Any:
    """JSON-ready: numpy scalars to Python, non-finite floats to null, paths and times to strings."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dt.datetime | dt.date):
        return value.isoformat()
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [_plain(v) for v in value]
    return value


class DuplicateEpisodeError(ValueError):
    """A row for a (task, episode_id, seed) the store already holds: each episode is recorded exactly once."""


class ResultsStore:
    """The episode table of one run folder (see the module docstring for the crash-safety contract).

    It refuses a second row for an episode (task, episode_id, seed) it holds for the same policy, checkpoint and
    method (a run folder holds one of those; a hand-made table may hold several). The keys are read once and then
    kept up to date by ``append``: the run folder has exactly one writer (its lock), and that writer is this store."""

    def __init__(self, run_dir: Path | str):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / EPISODES_FILE
        self.torn_lines = 0  # lines skipped by the latest read
        self._held: set[tuple] | None = None  # group + episode key of every row

    def append(self, row: Mapping[str, Any]) -> None:
        """Appends one finished episode. Every ``ROW_COLUMNS`` name is required (None where not applicable);
        ``finished_at`` defaults to now (UTC). Extra columns are kept."""
        row = {"finished_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), **row}
        missing = [c for c in ROW_COLUMNS if c not in row]
        if missing:
            raise ValueError(f"episode row lacks {', '.join(missing)}; required columns: {', '.join(ROW_COLUMNS)}")
        if not isinstance(row["success"], bool | np.bool_):
            raise ValueError(f"episode row 'success' must be a bool, got {row['success']!r}")
        key = _row_key(row)
        if self._held is None:
            self._held = {_row_key(r) for r in self.rows()}
        if key in self._held:
            task, episode_id, seed = key[len(GROUP_COLUMNS):]
            raise DuplicateEpisodeError(f"{self.path} already holds task {task!r} episode {episode_id} seed {seed} "
                                        f"of {'/'.join(map(str, key[:len(GROUP_COLUMNS)]))}; each (task, "
                                        f"episode_id, seed) is recorded once")
        line = json.dumps(_plain(row), allow_nan=False, ensure_ascii=False).encode() + b"\n"
        self.run_dir.mkdir(parents=True, exist_ok=True)
        created = not self.path.exists()
        fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            size = os.fstat(fd).st_size
            if size and os.pread(fd, 1, size - 1) != b"\n":  # a torn tail: an append that never returned
                os.ftruncate(fd, os.pread(fd, size, 0).rfind(b"\n") + 1)
            written = os.write(fd, line)
            while written < len(line):  # a short write is only possible on a full disk; finish the line
                written += os.write(fd, line[written:])
            os.fsync(fd)
        finally:
            os.close(fd)
        self._held.add(key)
        if created:
            fsync_folder(self.run_dir)  # make the new file's directory entry durable too

    def rows(self) -> list[dict[str, Any]]:
        """Every finished row in file order; a torn tail or an unreadable line is skipped (counted in ``torn_lines``)."""
        self.torn_lines = 0
        if not self.path.exists():
            return []
        *complete, tail = self.path.read_bytes().split(b"\n")
        rows = []
        for line in complete:
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                self.torn_lines += 1
                continue
            if isinstance(row, dict):
                rows.append(row)
            else:
                self.torn_lines += 1
        self.torn_lines += bool(tail.strip())
        if self.torn_lines:
            log.warning("%s: skipped %d torn or unreadable line(s) left by an interrupted write", self.path,
                        self.torn_lines)
        return rows

    def frame(self) -> pd.DataFrame:
        """The rows as a DataFrame, ``ROW_COLUMNS`` first (then extra columns), with bool/int key columns."""
        return rows_to_frame(self.rows())

    def done_keys(self) -> set[tuple[str, int, int]]:
        """(task, episode_id, seed) of every finished episode: what a resumed run skips."""
        return {_row_key(row)[len(GROUP_COLUMNS):] for row in self.rows()}


def _row_key(row: Mapping[str, Any]) -> tuple:
    """(policy, checkpoint, method, task, episode_id, seed) of a row."""
    return (*(str(row[c]) for c in GROUP_COLUMNS), str(row["task"]), int(row["episode_id"]), int(row["seed"]))


def parquet_table(frame: pd.DataFrame) -> pa.Table:
    """The frame as an Arrow table with the declared ``COLUMN_TYPES`` (extra columns keep their inferred types)."""
    fields = [pa.field(c, COLUMN_TYPES.get(c, pa.infer_type(frame[c].dropna().tolist() or [None])), nullable=True)
              for c in frame.columns]
    columns = [pa.array(frame[c].astype(object).where(frame[c].notna(), None).tolist(), type=field.type)
               for c, field in zip(frame.columns, fields, strict=True)]
    return pa.Table.from_arrays(columns, schema=pa.schema(fields))


def rows_to_frame(rows: list[Mapping[str, Any]]) -> pd.DataFrame:
    frame = pd.DataFrame(list(rows))
    extra = [c for c in frame.columns if c not in ROW_COLUMNS]
    frame = frame.reindex(columns=[*ROW_COLUMNS, *extra])
    if len(frame):
        frame["success"] = frame["success"].astype(bool)
        frame["episode_id"] = frame["episode_id"].astype(int)
        frame["seed"] = frame["seed"].astype(int)
    return frame


