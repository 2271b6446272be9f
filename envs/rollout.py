"""One episode, run the way SIMPLER's evaluators run it: every episode goes to the task's step limit.

ManiSkill sets ``terminated = success``, but SIMPLER ignores that and keeps stepping (an object can still slide off
after a first success); the reported success is the one at the final step. The step at which success first held is
recorded too, so an any-step success rate can be derived (and must be labelled as such). ``episode_outcome`` is the
one place these rules are written: ``run_episode`` and the evaluation worker (batched episodes) both call it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from envs.bridge import BridgeEnv, StepInfo
from simpler_scale.core.types import Observation

StepCallback = Callable[[int, Observation, np.ndarray, Observation, StepInfo], None]


@dataclass(frozen=True)
class EpisodeOutcome:
    """``success``: at the final step (SIMPLER's metric). ``first_success_step``: the 0-based index of the first step
    after which success held, or None. ``any_grasped`` / ``any_consecutive_grasp``: SIMPLER's partial metrics
    (source grasped at some step / for >= 5 consecutive steps). ``sim_seconds``: wall time in reset + steps."""

    success: bool
    first_success_step: int | None
    any_grasped: bool
    any_consecutive_grasp: bool
    steps: int
    sim_seconds: float


def run_episode(env: BridgeEnv, act: Callable[[Observation], np.ndarray], episode_id: int, seed: int = 0,
                on_step: StepCallback | None = None) -> EpisodeOutcome:
    """Resets ``env`` to ``episode_id``/``seed`` and runs exactly ``env.task.max_steps`` actions from ``act``.

    ``on_step(step_index, obs_before, action, obs_after, info)`` is called after every step (step_index 0-based).
    """
    observation = env.reset(episode_id=episode_id, seed=seed)
    infos = []
    for step_index in range(env.task.max_steps):
        action = np.asarray(act(observation), dtype=np.float64)
        next_observation, info = env.step(action)
        infos.append(info)
        if on_step is not None:
            on_step(step_index, observation, action, next_observation, info)
        observation = next_observation
    return episode_outcome(infos, env.sim_seconds)


def episode_outcome(infos: Sequence[StepInfo], sim_seconds: float) -> EpisodeOutcome:
    """The outcome of an episode from its steps' infos, one per executed action in order (step index = position)."""
    if not infos:
        raise ValueError("an episode outcome needs at least one executed step")
    last = infos[-1]
    return EpisodeOutcome(success=bool(last.success),
                          first_success_step=next((i for i, info in enumerate(infos) if info.success), None),
                          any_grasped=bool(last.is_src_obj_grasped),
                          any_consecutive_grasp=bool(last.consecutive_grasp), steps=len(infos),
                          sim_seconds=sim_seconds)
