"""A run folder's lifecycle: one writer at a time (an exclusive lock), the claim (``config.yaml``), run.log.

- The lock is ``fcntl.flock`` on ``<run>/.lock``, which holds the holder's pid and host. The kernel drops it when the
  holder exits or dies, so a stale lock of a dead process is taken over without any clean-up; a live holder makes a
  second writer fail at once instead of playing the same episodes twice.
- ``config.yaml`` holds the resolved configuration, its hash, and the episode plan the folder covers: the union of
  every invocation's tasks, episodes and seeds (the plan is not part of the hash, so a resume may widen it). A folder
  whose config differs is refused, naming the settings that differ, unless it holds no finished episode yet (then
  it is claimed anew: a command that failed before its first episode never blocks the corrected one).
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import yaml

from simpler_scale.evaluation.config import decisive_settings, settings_difference
from simpler_scale.results.folder import CONFIG_FILE, FolderError, fsync_folder, write_atomically

LOCK_FILE = ".lock"
RUN_LOG = "run.log"
PLAN_KEYS = ("tasks", "episodes", "seeds")


class RunFolderError(FolderError):
    """The run folder cannot be used as asked (exit code 2); the message says why and what to do."""


class RunLock:
    """The exclusive writer lock of a run folder, held from ``acquire`` until ``release`` or process exit."""

    def __init__(self, run_dir: Path):
        self.path = run_dir / LOCK_FILE
        self._file = None

    def acquire(self) -> RunLock:
        try:
            handle = open(self.path, "a+")  # noqa: SIM115 - held open for as long as the lock is held
        except OSError as error:
            raise RunFolderError(f"cannot open the lock file {self.path} ({error.strerror or error})") from None
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = _holder(handle.read())
            handle.close()
            raise RunFolderError(f"{self.path.parent} is being written by another run ({holder}); wait for it to "
                                 f"finish or choose another --out") from None
        handle.seek(0)
        handle.truncate()
        handle.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                 "since": datetime.now(UTC).isoformat(timespec="seconds")}) + "\n")
        handle.flush()
        self._file = handle
        return self

    def release(self) -> None:
        if self._file is not None:
            self._file.close()  # closing drops the flock; the file stays (removing it would race a new writer)
            self._file = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc_info) -> None:
        self.release()


def _holder(text: str) -> str:
    try:
        info = json.loads(text)
        return f"pid {info['pid']} on host {info['host']}, since {info['since']}"
    except (json.JSONDecodeError, KeyError, TypeError):
        return "a process that has not written its pid yet"


def saved_config(run_dir: Path) -> dict[str, Any] | None:
    path = run_dir / CONFIG_FILE
    if not path.exists():
        return None
    try:
        saved = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise RunFolderError(f"{path} cannot be read ({error}); choose another --out") from None
    return saved if isinstance(saved, dict) else None


def check_compatible(run_dir: Path, config: dict[str, Any], digest: str, finished_episodes: int) -> dict | None:
    """The folder's saved config if this run may continue it; raises if it holds finished episodes of another one."""
    saved = saved_config(run_dir)
    if saved is None or saved.get("config_hash") == digest:
        return saved
    if finished_episodes == 0:
        return None  # nothing finished under the old claim: the folder is free to take
    try:
        before = decisive_settings(saved, saved["method"], saved["checkpoint"])
        differences = "; ".join(settings_difference(before, decisive_settings(config, config["method"],
                                                                               config["checkpoint"])))
    except (KeyError, TypeError, ValueError):
        differences = f"hash {saved.get('config_hash')} vs {digest}"
    raise RunFolderError(f"{run_dir} holds {finished_episodes} episode(s) of a run with another configuration "
                         f"({differences}); choose another --out to start a new run")


def covered_plan(saved: dict[str, Any] | None, config: dict[str, Any], parse_episodes, get_task) -> dict[str, Any]:
    """The union of the saved plan and this run's: tasks and seeds in first-seen order, episodes as one expression
    (kept when equal; else the ids as a range or a list, or ``all`` when ids differ between the tasks)."""
    if saved is None or not all(key in saved for key in PLAN_KEYS):
        return {key: config[key] for key in PLAN_KEYS}
    tasks = list(dict.fromkeys([*saved["tasks"], *config["tasks"]]))
    seeds = list(dict.fromkeys([*saved["seeds"], *config["seeds"]]))
    if str(saved["episodes"]) == str(config["episodes"]):
        return {"tasks": tasks, "episodes": config["episodes"], "seeds": seeds}
    ids = sorted({episode for plan in (saved, config) for name in plan["tasks"]
                  for episode in parse_episodes(str(plan["episodes"]), get_task(name))})
    contiguous = ids == list(range(ids[0], ids[-1] + 1))
    explicit = f"{ids[0]}:{ids[-1] + 1}" if contiguous else ",".join(map(str, ids))
    try:
        for name in tasks:
            parse_episodes(explicit, get_task(name))
    except ValueError:
        explicit = "all"  # e.g. eggplant's ids beyond 23 with another task: "all" is the smallest cover
    return {"tasks": tasks, "episodes": explicit, "seeds": seeds}


def claim(run_dir: Path, config: dict[str, Any], digest: str, plan: dict[str, Any]) -> None:
    """Writes ``config.yaml`` atomically: the configuration, the covered plan, the hash."""
    text = yaml.safe_dump({**config, **plan, "config_hash": digest}, sort_keys=False)
    write_atomically(run_dir / CONFIG_FILE, lambda temp_path: temp_path.write_text(text))
    fsync_folder(run_dir)
