"""The shared queue of pending episodes: one ``RunJob`` per run folder, its pending episodes as ``WorkItem``s.

``plan_work`` orders the items so that every job of one policy replica (checkpoint, device, dtype, options) comes
before the next replica's (loading a 4B model costs more than an episode); ``take_next`` lets a worker keep the
replica it holds. Every finished ``EpisodeResult`` goes to ``RunJob.record``: only the driver writes results, so
local and Ray runs share one folder format and either can resume the other's run.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

import envs
from simpler_scale.evaluation.config import config_hash
from simpler_scale.evaluation.plan import EpisodeSpec, batches, plan_episodes
from simpler_scale.evaluation.worker import RunIdentity, policy_settings
from simpler_scale.results.episodes import ResultsStore
from simpler_scale.results.steps import StepsStore

log = logging.getLogger("simpler_scale")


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

    @classmethod
    def from_config(cls, config: dict[str, Any], run_dir: Path, rerun_connect: str | None = None) -> RunJob:
        """The job of a built configuration (``config.build_config``): its hash and its episodes in plan order."""
        tasks = [envs.get_task(name) for name in config["tasks"]]
        specs = plan_episodes(tasks, config["episodes"], config["seeds"], envs.parse_episodes)
        return cls(config, config_hash(config, config["method"], config["checkpoint"]), run_dir, specs,
                   rerun_connect)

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
    then job, then task, in batches of ≤ ``batch_size`` (``plan.batches``)."""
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
