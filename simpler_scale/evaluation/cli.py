"""How an evaluation command (``run``, ``sweep``) takes, claims and plays its run folders, and its log.

It ends through ``evaluation.exits.run_command`` with ``KEPT``: every way out keeps the finished episodes, and a
re-run of the same command resumes.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from pathlib import Path

import envs
from envs.bridge import maniskill_assets
from simpler_scale.evaluation.executors import execute_jobs
from simpler_scale.evaluation.executors.local import WorkerHolder
from simpler_scale.evaluation.executors.queue import RunJob, plan_work
from simpler_scale.evaluation.exits import Terminated, signals_as_interruptions
from simpler_scale.evaluation.run_folder import RunLock, check_compatible, claim, covered_plan
from simpler_scale.results.folder import prepare_folder

log = logging.getLogger("simpler_scale")

KEPT = "finished episodes are saved; re-run the same command to resume"
"""What an interrupted or failed ``run`` or ``sweep`` keeps (``run_command``'s ``what_stays``)."""


def run_log_handler(path: Path) -> logging.Handler:
    """A run folder's ``run.log``: each line timestamped."""
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s"))
    return handler


def setup_logging(run_log: Path | None = None) -> None:
    """The command's log: plain lines on stderr, and with ``run_log`` also that file, each line timestamped."""
    log.setLevel(logging.INFO)
    for handler in list(log.handlers):
        handler.close()
        log.removeHandler(handler)
    console = logging.StreamHandler(sys.stderr)
    console.setFormatter(logging.Formatter("%(message)s"))
    log.addHandler(console)
    if run_log is not None:
        log.addHandler(run_log_handler(run_log))
    log.propagate = False


def take_folders(jobs: list[RunJob], locks: contextlib.ExitStack, *, run_log: Path | None = None,
                 invocation: str | None = None) -> list[dict]:
    """Creates and locks every job's folder (the locks held in ``locks``) and checks it against its saved
    configuration, all before any folder is claimed; then starts the logging (``run_log`` gets ``invocation``).
    Returns each folder's covered plan, for ``claim_folders``."""
    saved = []
    for job in jobs:
        prepare_folder(job.run_dir)
        locks.enter_context(RunLock(job.run_dir))
        saved.append(check_compatible(job.run_dir, job.config, job.config_hash, len(job.store.done_keys())))
    setup_logging(run_log)
    if invocation is not None:
        log.info("invocation: %s (pid %d)", invocation, os.getpid())
    return [covered_plan(before, job.config, envs.parse_episodes, envs.get_task)
            for before, job in zip(saved, jobs, strict=True)]


def claim_folders(jobs: list[RunJob], plans: list[dict]) -> None:
    for job, plan in zip(jobs, plans, strict=True):
        claim(job.run_dir, job.config, job.config_hash, plan)


class ClaimedRuns:
    """The run folders of one command, taken and claimed on entering (``take_folders``, ``claim_folders``), played
    by ``play``, released on leaving.

    Locally the policy is loaded before the claim, so a checkpoint that cannot be loaded leaves the folders
    unclaimed; Ray's actors load theirs after it (a folder whose policy then fails to load holds no episode, so the
    corrected command claims it anew)."""

    def __init__(self, jobs: list[RunJob], *, executor: str, workers: int, batch_size: int, ray_address: str | None,
                 progress: bool, run_log: Path | None = None, invocation: str | None = None):
        self.jobs, self.executor, self.workers, self.batch_size = jobs, executor, workers, batch_size
        self.ray_address, self.progress, self.run_log, self.invocation = ray_address, progress, run_log, invocation
        self.holder: WorkerHolder | None = None
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> ClaimedRuns:
        with self._stack as stack:
            plans = take_folders(self.jobs, stack, run_log=self.run_log, invocation=self.invocation)
            log.info("assets: %s", maniskill_assets().source)
            if self.executor == "local":
                self.holder = stack.enter_context(contextlib.closing(WorkerHolder(self.batch_size)))
                items = plan_work(self.jobs, self.batch_size)
                if items:
                    self.holder.load(self.jobs[items[0].job])
            claim_folders(self.jobs, plans)
            self._stack = stack.pop_all()  # held until __exit__
        return self

    def __exit__(self, *exc_info) -> None:
        self._stack.close()

    def play(self, description: str) -> None:
        """Plays every pending episode; an interruption is logged with what is done, then raised on."""
        before = sum(len(job.store.done_keys()) for job in self.jobs)
        try:
            with signals_as_interruptions():  # an error a signal caused while playing is logged as the signal
                execute_jobs(self.jobs, executor=self.executor, workers=self.workers, batch_size=self.batch_size,
                             ray_address=self.ray_address, progress=self.progress, description=description,
                             holder=self.holder)
        except KeyboardInterrupt as interruption:
            done = [job.store.done_keys() for job in self.jobs]
            planned = sum(len(keys & {s.key for s in job.specs}) for keys, job in zip(done, self.jobs, strict=True))
            cause = "SIGTERM" if isinstance(interruption, Terminated) else "Ctrl-C (SIGINT)"
            log.warning("interrupted by %s after %d new episode(s); %d of %d planned are done", cause,
                        sum(map(len, done)) - before, planned, sum(len(job.specs) for job in self.jobs))
            raise
