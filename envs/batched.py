"""B episodes of one task stepped in lock-step behind one interface (the batched runner's env side).

Every Bridge episode runs to the task's step limit, so the episodes of a batch start and end together.
``make_batched_env`` picks the implementation: in this process for one slot (a subprocess would only add pickling).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from envs.bridge import BridgeEnv, StepInfo, make_env
from envs.tasks import Task, get_task
from simpler_scale.types import Observation


class SerialEnvs:
    """``size`` BridgeEnvs in this process, stepped one after the other."""

    def __init__(self, task: Task, size: int, **settings):
        self.task = task
        self.envs: list[BridgeEnv] = []
        try:
            for _ in range(size):
                self.envs.append(make_env(task, **settings))
        except BaseException:
            self.close()
            raise

    @property
    def size(self) -> int:
        return len(self.envs)

    def reset(self, episodes: Sequence[tuple[int, int]]) -> list[Observation]:
        """Resets the first ``len(episodes)`` slots to (episode_id, seed); the rest stay idle."""
        _check_count(len(episodes), self.size)
        return [env.reset(episode_id=episode_id, seed=seed)
                for env, (episode_id, seed) in zip(self.envs, episodes, strict=False)]

    def step(self, actions: np.ndarray) -> tuple[list[Observation], list[StepInfo]]:
        """Applies one (7,) action per reset slot, in slot order."""
        results = [env.step(action) for env, action in zip(self.envs, actions, strict=False)]
        return [obs for obs, _ in results], [info for _, info in results]

    def sim_seconds(self) -> list[float]:
        """Each slot's wall time in reset + steps since its last reset."""
        return [env.sim_seconds for env in self.envs]

    def close(self) -> None:
        for env in self.envs:
            env.close()
        self.envs = []


def _check_count(count: int, size: int) -> None:
    if not 1 <= count <= size:
        raise ValueError(f"a batch holds 1..{size} episodes, got {count}")


def make_batched_env(task: Task | str, size: int, **settings) -> SerialEnvs:
    """``size`` lock-step slots of ``task``; ``settings`` are ``make_env``'s (the config's ``env`` section)."""
    task = get_task(task) if isinstance(task, str) else task
    if size < 1:
        raise ValueError(f"batch size must be >= 1, got {size}")
    return SerialEnvs(task, size, **settings)
