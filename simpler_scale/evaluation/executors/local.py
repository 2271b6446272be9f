"""The in-process executor: one ``EpisodeWorker`` in this process, swapped only when the checkpoint changes.

``WorkerHolder`` is also what each Ray actor wraps (``executors.ray``), so both executors play a job the same way.
"""

from __future__ import annotations

from envs.bridge import maniskill_assets
from simpler_scale.evaluation.executors.queue import Progress, RunJob, WorkItem, replica_key
from simpler_scale.evaluation.plan import EpisodeSpec
from simpler_scale.evaluation.worker import EpisodeWorker, policy_settings


class WorkerHolder:
    """Holds at most one ``EpisodeWorker`` (one policy replica) and swaps it when a job needs another checkpoint."""

    def __init__(self, batch_size: int):
        self.batch_size = batch_size
        self.worker: EpisodeWorker | None = None
        self.loaded: str | None = None

    def load(self, job: RunJob) -> EpisodeWorker:
        """The ``EpisodeWorker`` for ``job``'s policy replica, built (or swapped in) when it is not the loaded one."""
        key = replica_key(job.config)
        if self.loaded != key:
            self.close()
            self.worker = EpisodeWorker(policy_settings(job.config), job.config["env"], self.batch_size)
            self.loaded = key
        return self.worker

    def play(self, job: RunJob, specs: tuple[EpisodeSpec, ...]) -> list:
        worker = self.load(job)
        identity = job.identity(worker.policy.checkpoint, maniskill_assets().source)
        return worker.play(list(specs), config=job.config, identity=identity, run_dir=job.run_dir,
                           record=bool(job.config["record"]), rerun_connect=job.rerun_connect)

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
        self.worker, self.loaded = None, None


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
