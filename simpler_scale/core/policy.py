"""The interfaces policy adapters offer (structural: adapters need not inherit anything).

``Policy`` is what the evaluation worker drives, episode by episode; every adapter has it, the scripted expert included.
``ChunkPolicy`` adds what the decoding methods and the benchmarks drive in a model-backed backbone: one batched
model call that predicts action chunks, and its token loop.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from torch import nn

from simpler_scale.core.methods import BatchChooser, DecodingMethod
from simpler_scale.core.traces import StepTrace
from simpler_scale.core.types import Observation


@runtime_checkable
class Policy(Protocol):
    name: str
    checkpoint: str  # what was loaded: a folder, a hub id, or "tiny"
    last_traces: list[StepTrace | None]  # per episode, the decision of the latest act that called the model for it
    last_trace: StepTrace | None  # ``last_traces[0]``
    decode_failures: list[int]  # per episode since ``reset``: model calls whose tokens decoded to no action (zeros ran)

    def reset(self, episodes: int = 1) -> None:
        """Starts ``episodes`` episodes played side by side (clears chunk executors, failure counts, traces)."""

    def act_batch(self, observations: Sequence[Observation], methods: Sequence[DecodingMethod] | None = None
                  ) -> np.ndarray:
        """The (B, 7) env actions of this control step for the B episodes, in at most one batched model call;
        ``methods`` (one per episode, each holding its episode's state) default to greedy."""

    def act(self, observation: Observation, method: DecodingMethod | None = None) -> np.ndarray:
        """``act_batch`` for the one episode started by ``reset()``."""

    def vision_attention_modules(self) -> list[nn.Module]:
        """Every self-attention module of the vision encoder, in layer order (empty for non-neural policies)."""


@dataclass(frozen=True)
class ChunkPrediction:
    """One batched model call's outcome, per observation."""

    chunks: np.ndarray  # (B, T, D) un-normalised actions, before chunk execution and the env mapping
    traces: list[StepTrace]
    decode_failed: list[bool]  # the tokens decoded to no action, so the chunk is zeros


@runtime_checkable
class ChunkPolicy(Policy, Protocol):
    def predict_chunks(self, observations: Sequence[Observation],
                       methods: Sequence[DecodingMethod] | None = None) -> ChunkPrediction:
        """One batched model call on B observations (greedy unless ``methods``); also sets ``last_traces``."""

    def token_loop(self, observations: Sequence[Observation]) -> Callable[[BatchChooser], list[list[int]]]:
        """The ``generate(choose)`` of one model call on B observations (see ``simpler_scale.core.methods``): it
        encodes the images inside, so each sample's vision temperature applies, and returns each sample's ids."""
