"""The interface every policy adapter offers the runner (structural: adapters need not inherit anything)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np
from torch import nn

from simpler_scale.core.methods import DecodingMethod
from simpler_scale.core.traces import StepTrace
from simpler_scale.core.types import Observation


@runtime_checkable
class Policy(Protocol):
    name: str
    checkpoint: str  # what was loaded: a folder, a hub id, or "tiny"
    last_traces: list[StepTrace | None]  # per episode, the decision of the latest act that called the model for it
    last_trace: StepTrace | None  # ``last_traces[0]``

    def reset(self, episodes: int = 1) -> None:
        """Starts ``episodes`` episodes played side by side (clears ensemblers, action queues, caches)."""

    def act_batch(self, observations: Sequence[Observation], methods: Sequence[DecodingMethod] | None = None
                  ) -> np.ndarray:
        """The (B, 7) env actions of this control step for the B episodes, in one batched model call; ``methods``
        (one per episode, each holding its episode's state) default to greedy."""

    def act(self, observation: Observation, method: DecodingMethod | None = None) -> np.ndarray:
        """``act_batch`` for the one episode started by ``reset()``."""

    def vision_attention_modules(self) -> list[nn.Module]:
        """Every self-attention module of the vision encoder, in layer order (empty for non-neural policies)."""
