"""ActionEnsembler against a hand-computed example."""

import numpy as np
import pytest

from policies.chunking import ActionEnsembler


def chunk(k: int) -> np.ndarray:
    """Chunk k predicts 10k + i for the step i after it (one action dimension, plus a constant one)."""
    return np.array([[10.0 * k + i, 1.0] for i in range(4)])


def test_hand_computed_example():
    """Weights exp(0.8·j), j = 0 for the oldest stored chunk:
    step 1: [10]                                 → 10
    step 2: [11, 20], w = (1, e^0.8)/Σ           → 0.3100255·11 + 0.6899745·20 = 17.20977
    step 3: [12, 21, 30], w = (1, e^0.8, e^1.6)/Σ → 25.35006
    step 4: [13, 22, 31, 40]                     → 34.18610
    step 5 (oldest chunk dropped): [23, 32, 41, 50] → 44.18610"""
    ensembler = ActionEnsembler(horizon=4, temp=-0.8)
    expected = [10.0, 17.20977033, 25.35006086, 34.18610126, 44.18610126]
    for k, want in enumerate(expected, start=1):
        action = ensembler.add(chunk(k))
        assert action.shape == (2,)
        assert action[0] == pytest.approx(want, abs=1e-7)
        assert action[1] == pytest.approx(1.0)
    ensembler.reset()
    assert ensembler.add(chunk(7))[0] == 70.0


def test_zero_temperature_is_a_plain_mean():
    ensembler = ActionEnsembler(horizon=2, temp=0.0)
    ensembler.add(chunk(1))
    assert ensembler.add(chunk(2))[0] == pytest.approx((11 + 20) / 2)


def test_bad_chunks_raise():
    ensembler = ActionEnsembler(horizon=4)
    with pytest.raises(ValueError, match="chunk"):
        ensembler.add(np.zeros((3, 7)))
    ensembler.add(np.zeros((4, 7)))
    with pytest.raises(ValueError, match="width"):
        ensembler.add(np.zeros((4, 6)))
