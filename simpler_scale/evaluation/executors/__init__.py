"""Executors: who plays the pending episodes of one or more run folders.

``queue`` holds the jobs and the order of their work items, ``local`` plays them in this process, ``ray`` on Ray
actors (each with its own policy replica); ``execute_jobs`` picks one. Only this package's ``ray`` module imports Ray,
and only when a run asks for it.
"""

from __future__ import annotations

import logging

from tqdm.contrib.logging import logging_redirect_tqdm

from simpler_scale.core.errors import RunFailure
from simpler_scale.evaluation.config import ConfigError, gpu_needs
from simpler_scale.evaluation.executors.local import WorkerHolder, run_in_process
from simpler_scale.evaluation.executors.queue import Progress, RunJob, plan_work

log = logging.getLogger("simpler_scale")


class ExecutorError(RunFailure, RuntimeError):
    """An episode that could not be played (e.g. its worker died more often than the retry bound allows)."""


class ClusterResourceError(ConfigError):
    """A Ray cluster that lacks what the command asks of it (GPUs for ``--workers``): a user's mistake, exit code 2."""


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
                from simpler_scale.evaluation.executors.ray import RayExecutor  # deferred: imports Ray

                # one GPU per worker when anything runs on one: the model, or the env's physics or renderer (an actor
                # with num_gpus=0 sees every GPU and would open GPU 0, unscheduled)
                gpus = int(any(gpu_needs(job.config) for job in jobs))
                ray_executor = RayExecutor(workers=workers, batch_size=batch_size, address=ray_address,
                                           gpus_per_worker=gpus)
                return ray_executor.run(jobs, items, bar)
            return run_in_process(jobs, items, batch_size=batch_size, progress=bar, holder=holder)
        finally:
            bar.close()
