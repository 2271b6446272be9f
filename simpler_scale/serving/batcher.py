"""Dynamic batching: requests of every connection wait in one queue; one model worker takes up to ``max_batch`` of
them, waiting at most ``max_wait`` seconds after the oldest arrived for more, and makes one batched
``predict_chunks`` call per method setting among them (``MethodBatch`` decodes one method with one set of settings;
each row has its own method object, so its own γ, sampler and history). The call runs on a thread of its own, off the
event loop, so pings and other clients are answered meanwhile. A row's outcome does not depend on its batch mates,
the guarantee ``--batch-size`` gives in-process."""

from __future__ import annotations

import asyncio
import collections
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from simpler_scale.core.methods import DecodingMethod
from simpler_scale.core.policy import ChunkPrediction
from simpler_scale.core.traces import StepTrace
from simpler_scale.core.types import Observation

Predict = Callable[[Sequence[Observation], Sequence[DecodingMethod]], ChunkPrediction]


@dataclass(frozen=True)
class Outcome:
    """One request's share of a batched model call."""

    chunk: np.ndarray  # (T, D) un-normalised, as the backbone computed it
    trace: StepTrace
    decode_failed: bool
    ids: list[int]
    batch_size: int  # rows of the model call it rode in
    queue_ms: float  # from its arrival to the start of that call
    model_ms: float  # that call's duration


@dataclass
class _Job:
    observation: Observation
    method: DecodingMethod
    future: asyncio.Future
    arrived: float


class DynamicBatcher:
    def __init__(self, predict: Predict, *, max_batch: int = 16, max_wait: float = 0.005):
        if max_batch < 1 or max_wait < 0:
            raise ValueError(f"max_batch must be >= 1 and max_wait >= 0, got {max_batch} and {max_wait}")
        self.predict, self.max_batch, self.max_wait = predict, max_batch, max_wait
        self._pending: collections.deque[_Job] = collections.deque()
        self._arrived: asyncio.Event | None = None
        self._model = ThreadPoolExecutor(max_workers=1, thread_name_prefix="model")
        self.batch_sizes: collections.Counter[int] = collections.Counter()  # model calls per batch size

    def _event(self) -> asyncio.Event:
        if self._arrived is None:
            self._arrived = asyncio.Event()
        return self._arrived

    async def submit(self, observation: Observation, method: DecodingMethod) -> Outcome:
        """This request's outcome, once a batched call that includes it has run."""
        future = asyncio.get_running_loop().create_future()
        self._pending.append(_Job(observation, method, future, time.monotonic()))
        self._event().set()
        return await future

    async def run(self) -> None:
        """The model worker's loop (a task beside the server); runs until cancelled."""
        arrived = self._event()
        try:
            while True:
                while not self._pending:
                    arrived.clear()
                    await arrived.wait()
                deadline = self._pending[0].arrived + self.max_wait
                while len(self._pending) < self.max_batch and (remaining := deadline - time.monotonic()) > 0:
                    arrived.clear()
                    try:
                        await asyncio.wait_for(arrived.wait(), remaining)
                    except TimeoutError:
                        break
                jobs = [self._pending.popleft() for _ in range(min(self.max_batch, len(self._pending)))]
                groups: dict[tuple, list[_Job]] = {}
                for job in jobs:
                    if not job.future.done():  # a client that went away while it waited
                        groups.setdefault(job.method.settings(), []).append(job)
                for group in groups.values():
                    await self._call(group)
        finally:
            self._model.shutdown(wait=False, cancel_futures=True)

    async def _call(self, jobs: list[_Job]) -> None:
        started = time.monotonic()
        try:
            prediction = await asyncio.get_running_loop().run_in_executor(
                self._model, self.predict, [job.observation for job in jobs], [job.method for job in jobs])
        except Exception as error:  # a bug or a model failure: every request of the call gets it
            for job in jobs:
                if not job.future.done():
                    job.future.set_exception(error)
            return
        model_ms = (time.monotonic() - started) * 1000
        self.batch_sizes[len(jobs)] += 1
        for row, job in enumerate(jobs):
            if not job.future.done():
                job.future.set_result(Outcome(prediction.chunks[row], prediction.traces[row],
                                              bool(prediction.decode_failed[row]), list(prediction.ids[row]),
                                              len(jobs), (started - job.arrived) * 1000, model_ms))
