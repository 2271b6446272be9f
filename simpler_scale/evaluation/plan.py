"""Which episodes a run plays, and in which lock-step batches.

An episode is a plain ``EpisodeSpec`` (task, episode id, seed) and is decided by its spec alone (its method's
generator is seeded from the spec), so a resumed, sharded or batched run gives the same rows as an uninterrupted
one-at-a-time run.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class EpisodeSpec:
    task: str
    episode_id: int
    seed: int

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.task, self.episode_id, self.seed)

    @property
    def sampler_seed(self) -> int:
        """The method's generator seed: a function of the spec only, so results do not depend on run order."""
        return zlib.crc32(f"{self.task}/{self.episode_id}/{self.seed}".encode())


def plan_episodes(tasks: Iterable[Any], episodes: str, seeds: Iterable[int],
                  parse_episodes: Callable[[str, Any], list[int]]) -> list[EpisodeSpec]:
    """Task-major order (one env per task), then seed, then episode id."""
    return [EpisodeSpec(task.name, episode_id, seed)
            for task in tasks for seed in seeds for episode_id in parse_episodes(episodes, task)]


def batches(specs: list[EpisodeSpec], batch_size: int) -> Iterator[list[EpisodeSpec]]:
    """Consecutive groups of at most ``batch_size`` specs of one task, in plan order."""
    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    for task in dict.fromkeys(s.task for s in specs):
        of_task = [s for s in specs if s.task == task]
        for start in range(0, len(of_task), batch_size):
            yield of_task[start:start + batch_size]
