"""Chunk-to-step execution, written once for every backbone that predicts action chunks.

A backbone predicts a chunk of future actions per model call; a per-episode ``ChunkExecutor`` turns chunks into one
action per control step and says when the next call is due. ``ChunkPolicyBase`` is the ``Policy`` episode side
built on it: each control step asks which episodes need a chunk, makes one batched ``predict_chunks`` call for
those, feeds their executors and takes every episode's next action.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from policies.bridge_io import to_env_action
from simpler_scale.core.methods import DecodingMethod, Greedy
from simpler_scale.core.policy import ChunkPrediction
from simpler_scale.core.traces import StepTrace
from simpler_scale.core.types import Observation


class ChunkExecutor(Protocol):
    """One episode's chunk-to-step execution."""

    def needs_chunk(self) -> bool:
        """Whether this control step needs a fresh chunk (a model call) before ``next_action``."""

    def add(self, chunk: np.ndarray) -> object:
        """Takes a (T, D) chunk predicted at this control step (what it returns, if anything, is not used)."""

    def next_action(self) -> np.ndarray:
        """The (D,) action of this control step."""


class ActionEnsembler:
    """Temporal ensembling, as SIMPLER's SpatialVLA/Octo evaluators do it: a chunk every step, and the action for now
    is the stored chunks' weighted mean prediction for now.

    The chunk added i calls ago predicted the present in its row i. Weights are ∝ exp(−temp·j) with j = 0 for the
    oldest of the last ``horizon`` chunks, so the default temp = −0.8 makes the newest prediction weigh most
    (SimplerEnv's ``ActionEnsembler(pred_action_horizon=4, action_ensemble_temp=-0.8)``).
    """

    def __init__(self, horizon: int = 4, temp: float = -0.8):
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.horizon, self.temp = horizon, temp
        self._chunks: deque[np.ndarray] = deque(maxlen=horizon)
        self._action: np.ndarray | None = None

    def reset(self) -> None:
        self._chunks.clear()
        self._action = None

    def needs_chunk(self) -> bool:
        return True

    def add(self, chunk: np.ndarray) -> np.ndarray:
        """Stores ``chunk`` and returns the ensembled action for now (also ``next_action``'s)."""
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[0] < self.horizon:
            raise ValueError(f"a chunk must be (T >= {self.horizon}, D), got shape {chunk.shape}")
        if self._chunks and chunk.shape[1] != self._chunks[0].shape[1]:
            raise ValueError(f"chunk width {chunk.shape[1]} differs from the stored {self._chunks[0].shape[1]}")
        self._chunks.append(chunk)
        n = len(self._chunks)
        predictions = np.stack([c[n - 1 - j] for j, c in enumerate(self._chunks)])
        weights = np.exp(-self.temp * np.arange(n))
        self._action = (weights / weights.sum()) @ predictions
        return self._action

    def next_action(self) -> np.ndarray:
        if self._action is None:
            raise RuntimeError("the ensembler needs a chunk every control step; add() one first")
        action, self._action = self._action, None
        return action


class ActionQueue:
    """Open-loop execution: the first ``steps`` actions of a chunk, one per control step, then the next chunk (the
    community SIMPLER wrappers' π0-FAST execution)."""

    def __init__(self, steps: int):
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        self.steps = steps
        self._queue: deque[np.ndarray] = deque()

    def needs_chunk(self) -> bool:
        return not self._queue

    def add(self, chunk: np.ndarray) -> None:
        if np.ndim(chunk) != 2 or len(chunk) < self.steps:
            raise ValueError(f"a chunk must be (T >= {self.steps}, D), got shape {np.shape(chunk)}")
        self._queue.extend(chunk[: self.steps])

    def next_action(self) -> np.ndarray:
        if not self._queue:
            raise RuntimeError("the queue is used up; add() a chunk first")
        return self._queue.popleft()


class ChunkPolicyBase(ABC):
    """A ``ChunkPolicy``'s episode side, written once: a subclass gives ``_predict_chunks`` (its model call),
    ``new_executor`` (its backbone's chunk execution) and ``token_loop``; chunks are Bridge actions, mapped to the
    env's by ``to_env_action``."""

    @abstractmethod
    def _predict_chunks(self, observations: Sequence[Observation], methods: Sequence[DecodingMethod]
                        ) -> ChunkPrediction:
        """The backbone's batched model call: chunks, traces and decode failures, one per observation."""

    @abstractmethod
    def new_executor(self) -> ChunkExecutor:
        """A fresh episode's chunk execution, as the backbone's evaluators run it."""

    def reset(self, episodes: int = 1) -> None:
        """Starts ``episodes`` episodes played side by side (fresh executors, greedy defaults, no traces)."""
        self.executors = [self.new_executor() for _ in range(episodes)]
        self.greedy = [Greedy() for _ in range(episodes)]
        self.last_traces: list[StepTrace | None] = [None] * episodes
        self.decode_failures = [0] * episodes

    @property
    def last_trace(self) -> StepTrace | None:
        """The first episode's latest decision (the whole story when one episode is played)."""
        return self.last_traces[0]

    def act_batch(self, observations: Sequence[Observation], methods: Sequence[DecodingMethod] | None = None
                  ) -> np.ndarray:
        """The (B, 7) env actions of the B episodes started by ``reset(B)``; the model runs, in one batched call, for
        the episodes whose executor needs a chunk (``last_traces`` is None for the others)."""
        if len(observations) != len(self.executors):
            raise ValueError(f"{len(observations)} observations for {len(self.executors)} episodes; call "
                             f"reset({len(observations)}) first")
        methods = _one_method_each(observations, self.greedy if methods is None else methods)
        calling = [b for b, executor in enumerate(self.executors) if executor.needs_chunk()]
        traces: list[StepTrace | None] = [None] * len(observations)
        if calling:
            prediction = self.predict_chunks([observations[b] for b in calling], [methods[b] for b in calling])
            for b, chunk, trace, failed in zip(calling, prediction.chunks, prediction.traces,
                                               prediction.decode_failed, strict=True):
                self.executors[b].add(chunk)
                traces[b] = trace
                self.decode_failures[b] += failed
        self.last_traces = traces
        return np.stack([to_env_action(executor.next_action()) for executor in self.executors])

    def act(self, observation: Observation, method: DecodingMethod | None = None) -> np.ndarray:
        """The 7-D env action of the one episode started by ``reset()``."""
        return self.act_batch([observation], None if method is None else [method])[0]

    def predict_chunks(self, observations: Sequence[Observation],
                       methods: Sequence[DecodingMethod] | None = None) -> ChunkPrediction:
        """One batched model call on B observations, before chunk execution and the env mapping; greedy (a fresh
        method per observation) unless ``methods`` are given. Sets ``last_traces`` to the call's B traces."""
        if not observations:
            raise ValueError("predict_chunks needs at least one observation")
        methods = _one_method_each(observations, [Greedy() for _ in observations] if methods is None else methods)
        prediction = self._predict_chunks(observations, methods)
        self.last_traces = list(prediction.traces)
        return prediction


def _one_method_each(observations: Sequence[Observation], methods: Sequence[DecodingMethod]) -> list[DecodingMethod]:
    if len(methods) != len(observations):
        raise ValueError(f"one decoding method per observation: got {len(methods)} for {len(observations)}")
    return list(methods)
