"""The Ray executor: one actor per worker, each holding one policy replica and its envs (``WorkerHolder``).

The driver keeps the queue of ``WorkItem``s and gives the next one to whichever actor is free (preferring an item of
the checkpoint that actor already holds), so fast workers take more. Every finished ``EpisodeResult`` comes back to
the driver, which alone appends rows to the run folders. An actor whose process dies (killed, out of memory, node
lost) is replaced and its item goes back to the front of the queue, at most ``max_retries`` times per item; then the
run stops with an error naming the episodes. Without an address a local Ray cluster is started for the run and shut
down after it; with one, the run joins that cluster and leaves it running.

GPU work asks one GPU per actor; the cluster's GPUs are checked before any actor starts (an actor Ray cannot place
is never scheduled, and waiting for it would never end), and every wait on an actor is bounded: its start by
``SIMPLER_RAY_START_TIMEOUT`` seconds, the time without any finished work item by ``SIMPLER_RAY_STALL_TIMEOUT``.
"""

from __future__ import annotations

import copy
import logging
import os
from collections import Counter
from dataclasses import dataclass

import ray
from ray.exceptions import GetTimeoutError, RayActorError, RayTaskError

from simpler_scale.core.errors import RunFailure, UserError
from simpler_scale.evaluation.executors import ClusterResourceError, ExecutorError
from simpler_scale.evaluation.executors.local import WorkerHolder
from simpler_scale.evaluation.executors.queue import Progress, RunJob, WorkItem, replica_key, take_next

log = logging.getLogger("simpler_scale")

START_TIMEOUT_S = float(os.environ.get("SIMPLER_RAY_START_TIMEOUT", 300))
"""How long an actor may take to be scheduled and start its process."""
STALL_TIMEOUT_S = float(os.environ.get("SIMPLER_RAY_STALL_TIMEOUT", 6 * 3600))
"""How long the run waits without any work item finishing (a full-size model on CPUs takes hours per batch)."""


def actor_device(device: str) -> str:
    """The device inside a Ray actor: Ray shows the actor only its own GPU (``CUDA_VISIBLE_DEVICES``), which torch
    then calls ``cuda:0``, so any ``cuda:N`` of the command is that GPU (``cuda:1`` would be an invalid ordinal)."""
    return "cuda" if device.startswith("cuda") and ray.get_gpu_ids() else device


class EpisodeActor:
    """A Ray actor around one ``WorkerHolder``: loads a policy replica lazily and plays the items it is given."""

    def __init__(self, batch_size: int):
        self.holder = WorkerHolder(batch_size)

    def pid(self) -> int:
        return os.getpid()

    def play(self, job: RunJob, specs: tuple) -> list:
        here = copy.copy(job)  # the device is not a decisive setting: the rows and the hash stay the same
        here.config = {**job.config, "device": actor_device(job.config["device"])}
        return self.holder.play(here, specs)


@dataclass
class _Slot:
    actor: ray.actor.ActorHandle
    pid: int
    loaded: str | None = None  # the replica key of the policy the actor holds


class RayExecutor:
    def __init__(self, *, workers: int, batch_size: int, address: str | None = None, gpus_per_worker: int = 0,
                 max_retries: int = 2, start_timeout: float = START_TIMEOUT_S, stall_timeout: float = STALL_TIMEOUT_S):
        self.workers, self.batch_size, self.address = workers, batch_size, address
        self.gpus_per_worker, self.max_retries = gpus_per_worker, max_retries
        self.start_timeout, self.stall_timeout = start_timeout, stall_timeout
        self.slots: list[_Slot] = []
        self.restarts = 0  # actors replaced after their process died

    def worker_pids(self) -> list[int]:
        return [slot.pid for slot in self.slots]

    def run(self, jobs: list[RunJob], items: list[WorkItem], progress: Progress) -> int:
        """Plays ``items`` on ``workers`` actors; returns the number of episodes played."""
        if not items:
            return 0
        started_here = not ray.is_initialized()
        if started_here:
            if self.address is None:  # a small private cluster: one CPU per worker, no dashboard
                ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=False,
                         logging_level=logging.WARNING)
            else:
                ray.init(address=self.address, log_to_driver=False, logging_level=logging.WARNING)
        try:
            self.check_cluster()
            self.slots = [self._start_actor() for _ in range(min(self.workers, len(items)))]
            log.info("ray: %d worker(s), pids %s", len(self.slots), ", ".join(map(str, self.worker_pids())))
            return self._drive(jobs, list(items), progress)
        finally:
            for slot in self.slots:
                ray.kill(slot.actor)
            self.slots = []
            if started_here:
                ray.shutdown()

    def check_cluster(self) -> None:
        """Refuses a cluster with fewer GPUs than ``workers`` GPU actors need (an autoscaling cluster reports only the
        nodes it has now)."""
        need, have = self.workers * self.gpus_per_worker, ray.cluster_resources().get("GPU", 0)
        if need > have:
            raise ClusterResourceError(
                f"--workers {self.workers} with GPU work (the device or an env backend) needs {need:g} GPU(s), one per "
                f"worker; the Ray cluster has {have:g}: use --workers {int(have)} or fewer" if have else
                "GPU work (the device or an env backend) needs a GPU per worker; the Ray cluster has none")

    def _start_actor(self) -> _Slot:
        actor = ray.remote(num_cpus=1, num_gpus=self.gpus_per_worker, max_restarts=0)(EpisodeActor).remote(
            self.batch_size)
        try:
            return _Slot(actor, ray.get(actor.pid.remote(), timeout=self.start_timeout))
        except GetTimeoutError:
            ray.kill(actor)
            raise ExecutorError(f"a Ray worker (1 CPU, {self.gpus_per_worker} GPU) did not start within "
                                f"{self.start_timeout:g} s (SIMPLER_RAY_START_TIMEOUT); the cluster has free "
                                f"{ray.available_resources()}") from None

    def _next_finished(self, running: dict, jobs: list[RunJob]) -> ray.ObjectRef:
        ready, _ = ray.wait(list(running), num_returns=1, timeout=self.stall_timeout)
        if not ready:
            playing = "; ".join(item.describe(jobs) for _, item in running.values())
            raise ExecutorError(f"no work item finished in {self.stall_timeout:g} s (SIMPLER_RAY_STALL_TIMEOUT) on "
                                f"{len(running)} worker(s), playing {playing}")
        return ready[0]

    def _drive(self, jobs: list[RunJob], queue: list[WorkItem], progress: Progress) -> int:
        running: dict[ray.ObjectRef, tuple[_Slot, WorkItem]] = {}
        idle = list(self.slots)
        failures: Counter[WorkItem] = Counter()
        played = 0
        while queue or running:
            while idle and queue:
                slot = idle.pop(0)
                item = take_next(queue, jobs, slot.loaded)
                slot.loaded = replica_key(jobs[item.job].config)
                running[slot.actor.play.remote(jobs[item.job], item.specs)] = (slot, item)
            ready = self._next_finished(running, jobs)
            slot, item = running.pop(ready)
            try:
                results = ray.get(ready)
            except RayActorError as error:
                failures[item] += 1
                if failures[item] > self.max_retries:
                    raise ExecutorError(f"{item.describe(jobs)}: the worker playing it died {failures[item]} times "
                                        f"(last: {type(error).__name__}); giving up after {self.max_retries} "
                                        f"retries") from None
                log.warning("worker pid %d died playing %s; it goes back to the queue (retry %d of %d)", slot.pid,
                            item.describe(jobs), failures[item], self.max_retries)
                queue.insert(0, item)
                self.slots.remove(slot)
                replacement = self._start_actor()
                self.slots.append(replacement)
                idle.append(replacement)
                self.restarts += 1
                continue
            except RayTaskError as error:  # the worker raised: a user error (checkpoint, option) or a failure (a dead
                if isinstance(error.cause, UserError | RunFailure):  # env worker) ends the command as it would locally
                    raise error.cause from None
                raise
            for result in results:
                jobs[item.job].record(result)
                progress.update(result.row)
                played += 1
            idle.append(slot)
        return played
