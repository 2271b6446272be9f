"""Temporal ensembling of action chunks, as SIMPLER's SpatialVLA/Octo evaluators do it."""

from __future__ import annotations

from collections import deque

import numpy as np


class ActionEnsembler:
    """Keeps the last ``horizon`` chunks; the action for now is their weighted mean prediction for now.

    The chunk added i calls ago predicted the present in its row i. Weights are ∝ exp(−temp·j) with j = 0 for the
    oldest stored chunk, so the default temp = −0.8 makes the newest prediction weigh most (SimplerEnv's
    ``ActionEnsembler(pred_action_horizon=4, action_ensemble_temp=-0.8)``). ``reset()`` per episode.
    """

    def __init__(self, horizon: int = 4, temp: float = -0.8):
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.horizon, self.temp = horizon, temp
        self._chunks: deque[np.ndarray] = deque(maxlen=horizon)

    def reset(self) -> None:
        self._chunks.clear()

    def add(self, chunk: np.ndarray) -> np.ndarray:
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[0] < self.horizon:
            raise ValueError(f"a chunk must be (T >= {self.horizon}, D), got shape {chunk.shape}")
        if self._chunks and chunk.shape[1] != self._chunks[0].shape[1]:
            raise ValueError(f"chunk width {chunk.shape[1]} differs from the stored {self._chunks[0].shape[1]}")
        self._chunks.append(chunk)
        n = len(self._chunks)
        predictions = np.stack([c[n - 1 - j] for j, c in enumerate(self._chunks)])
        weights = np.exp(-self.temp * np.arange(n))
        return (weights / weights.sum()) @ predictions
