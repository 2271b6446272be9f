"""Executors: who plays the pending episodes of one or more run folders, and in what order.

A ``RunJob`` is one run folder (its resolved config, hash and ``ResultsStore``). ``plan_work`` turns the jobs' pending
episodes into ``WorkItem``s — batches of at most ``batch_size`` specs of one task of one job — ordered so that every
job of one checkpoint comes before the next checkpoint (loading a 4B model costs more than an episode). An executor
hands the items to ``EpisodeWorker``s (in this process, or Ray actors in ``executors.ray``) and passes every finished
``EpisodeResult`` to ``RunJob.record``: only the driver writes results, so local and Ray runs share one folder format
and either can resume the other's run.

This module imports nothing of Ray; ``simpler_scale.evaluation.executors.ray`` does.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm.contrib.logging import logging_redirect_tqdm

from simpler_scale.evaluation.worker import EpisodeSpec, RunIdentity, batches, policy_settings
from simpler_scale.results.episodes import ResultsStore
from simpler_scale.results.steps import StepsStore

log = logging.getLogger("simpler_scale")


class ExecutorError(RuntimeError):
    """An episode that could not be played (e.g. its worker died more often than the retry bound allows)."""


@dataclass
class RunJob:
    """One run folder to complete: its resolved config (with ``method`` and ``checkpoint``) and planned specs."""

    config: dict[str, Any]
    config_hash: str
    run_dir: Path
    specs: list[EpisodeSpec]
    rerun_connect: str | None = None
    store: ResultsStore = field(init=False)
    episode_log: logging.Logger | None = None  # also gets each episode's line (a sweep's per-folder run.log)
    steps_store: StepsStore | None = field(init=False, default=None)  # opened at the first record (under the lock)

    def __post_init__(self):
        self.run_dir = Path(self.run_dir)
        self.store = ResultsStore(self.run_dir)

    @property
    def label(self) -> str:
        return self.run_dir.name

    def pending(self) -> list[EpisodeSpec]:
        done = self.store.done_keys()
        return [spec for spec in self.specs if spec.key not in done]

    def identity(self, checkpoint: str, asset_source: str) -> RunIdentity:
        """The row columns of this run; ``checkpoint`` is what the worker's policy reports it loaded."""
        return RunIdentity(policy=self.config["policy"], checkpoint=checkpoint, method=self.config["method"],
                           config_hash=self.config_hash, asset_source=asset_source)

    def record(self, result) -> None:
        """Writes one finished ``EpisodeResult`` — its steps, then its row (the driver's only writes) — and logs it."""
        if self.steps_store is None:
            self.steps_store = StepsStore(self.run_dir, self.store.done_keys())
        self.steps_store.write(result.row, result.steps)
        self.store.append(result.row)
        row, spec = result.row, result.spec
        line = "%s %s episode %d seed %d: %s, grasped=%s, %d steps, policy %.1fs, sim %.1fs%s"
        args = (self.label, spec.task, spec.episode_id, spec.seed, "success" if row["success"] else "failure",
                row["any_grasped"], row["steps"], row["policy_seconds"], row["sim_seconds"],
                f", u_mean={row['u_mean']:.3f}" if row["u_mean"] is not None else "")
        (self.episode_log or log).info(line, *args)


@dataclass(frozen=True)
class WorkItem:
    """A batch of specs of one task of ``jobs[job]``, played in lock-step by one worker."""

    job: int
    specs: tuple[EpisodeSpec, ...]

    def describe(self, jobs: list[RunJob]) -> str:
        episodes = ", ".join(f"{s.task} episode {s.episode_id} seed {s.seed}" for s in self.specs)
        return f"{jobs[self.job].label}: {episodes}"


def replica_key(config: dict[str, Any]) -> str:
    """Jobs with equal keys share one loaded policy replica (same checkpoint, device, dtype, options)."""
    return repr(sorted(policy_settings(config).items()))


def plan_work(jobs: list[RunJob], batch_size: int) -> list[WorkItem]:
    """The pending episodes of every job as work items: grouped by policy replica (in order of first appearance),
    then job, then task, in batches of ≤ ``batch_size`` (``runner.batches``)."""
    groups: dict[str, list[int]] = {}
    for index, job in enumerate(jobs):
        groups.setdefault(replica_key(job.config), []).append(index)
    return [WorkItem(index, tuple(batch)) for indices in groups.values() for index in indices
            for batch in batches(jobs[index].pending(), batch_size)]


def take_next(queue: list[WorkItem], jobs: list[RunJob], loaded: str | None) -> WorkItem:
    """Pops the first item for the checkpoint a worker has ``loaded`` (so it keeps its replica), else the first."""
    for position, item in enumerate(queue):
        if replica_key(jobs[item.job].config) == loaded:
            return queue.pop(position)
    return queue.pop(0)


class Progress:
    """One progress bar for all jobs, and an ETA logged once after the first episodes (also without a bar)."""

    def __init__(self, total: int, *, enabled: bool, description: str, eta_after: int = 1,
                 clock: Callable[[], float] = time.monotonic):
        import sys

        from tqdm import tqdm

        self.total, self.eta_after, self.clock = total, eta_after, clock
        self.started, self.finished, self.successes = clock(), 0, 0
        self.bar = tqdm(total=total, desc=description, unit="ep", disable=not enabled, file=sys.stderr)

    def update(self, row: dict[str, Any]) -> None:
        self.finished += 1
        self.successes += bool(row["success"])
        self.bar.update(1)
        self.bar.set_postfix(success=f"{self.successes / self.finished:.0%}")
        if self.finished == min(self.eta_after, self.total) and self.finished < self.total:
            elapsed = self.clock() - self.started
            remaining = elapsed / self.finished * (self.total - self.finished)
            log.info("%d of %d episodes in %.0f s; ETA %.1f min for the remaining %d", self.finished, self.total,
                     elapsed, remaining / 60, self.total - self.finished)

    def close(self) -> None:
        self.bar.close()


def run_in_process(jobs: list[RunJob], items: list[WorkItem], *, batch_size: int, progress: Progress,
                   holder: WorkerHolder | None = None) -> int:
    """Plays ``items`` with one ``EpisodeWorker`` in this process (``holder``'s, if one was loaded already),
    reloading the policy only when the checkpoint changes; returns the number of episodes played."""
    holder, played = holder or WorkerHolder(batch_size), 0
    try:
        for item in items:
            for result in holder.play(jobs[item.job], item.specs):
                jobs[item.job].record(result)
                progress.update(result.row)
                played += 1
    finally:
        holder.close()
    return played


class WorkerHolder:
    """Holds at most one ``EpisodeWorker`` (one policy replica) and swaps it when a job needs another checkpoint.

    A Ray actor wraps one of these, so an actor and the in-process executor play a job the same way."""

    def __init__(self, batch_size: int):
        self.batch_size = batch_size
        self.worker = None
        self.loaded: str | None = None

    def load(self, job: RunJob):
        """The ``EpisodeWorker`` for ``job``'s policy replica, built (or swapped in) when it is not the loaded one."""
        from simpler_scale.evaluation.worker import EpisodeWorker

        key = replica_key(job.config)
        if self.loaded != key:
            self.close()
            self.worker = EpisodeWorker(policy_settings(job.config), job.config["env"], self.batch_size)
            self.loaded = key
        return self.worker

    def play(self, job: RunJob, specs: tuple[EpisodeSpec, ...]) -> list:
        from envs.bridge import maniskill_assets

        worker = self.load(job)
        identity = job.identity(worker.policy.checkpoint, maniskill_assets().source)
        return worker.play(list(specs), config=job.config, identity=identity, run_dir=job.run_dir,
                           record=bool(job.config["record"]), rerun_connect=job.rerun_connect)

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
        self.worker, self.loaded = None, None


def execute_jobs(jobs: list[RunJob], *, executor: str = "local", workers: int = 1, batch_size: int = 1,
                 ray_address: str | None = None, progress: bool = True, description: str = "episodes",
                 holder: WorkerHolder | None = None) -> int:
    """Plays every pending episode of ``jobs`` with the chosen executor; returns how many were played. ``holder``:
    the local executor's worker, when the caller loaded it already (it is closed at the end)."""
    for job in jobs:
        done = len(job.specs) - len(job.pending())
        if done:
            log.info("%s: resuming, %d of %d episodes are already done", job.label, done, len(job.specs))
    items = plan_work(jobs, batch_size)
    if not items:
        log.info("nothing left to run: all %d episodes are already done", sum(len(job.specs) for job in jobs))
        return 0
    bar = Progress(sum(len(item.specs) for item in items), enabled=progress, description=description,
                   eta_after=workers * batch_size)
    with logging_redirect_tqdm(loggers=[log]):  # log lines go above the bar, not glued to its end
        try:
            if executor == "ray":
                from simpler_scale.evaluation.executors.ray import RayExecutor

                gpus = int(any(str(job.config["device"]).startswith("cuda") for job in jobs))
                ray_executor = RayExecutor(workers=workers, batch_size=batch_size, address=ray_address,
                                           gpus_per_worker=gpus)
                return ray_executor.run(jobs, items, bar)
            return run_in_process(jobs, items, batch_size=batch_size, progress=bar, holder=holder)
        finally:
            bar.close()
