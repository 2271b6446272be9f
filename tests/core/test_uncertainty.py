"""Uncertainty measures against independent float64 evaluations of their definitions and their closed-form ends."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from simpler_scale.core.uncertainty import (
    NORMALIZED_METRICS,
    gini_impurity,
    max_prob_uncertainty,
    normalized_entropy,
    self_certainty_uncertainty,
    self_uncertainty,
)
from simpler_scale.core.vocab import VocabSlice

EPS = 1e-12


def reference_u(logits: np.ndarray, eps: float = EPS) -> float:
    """Σ p·log(q_high/q_low) with explicit float64 reference distributions (the authors' q_low)."""
    logits = logits.astype(np.float64)
    p = np.exp(logits - logits.max())
    p /= p.sum()
    n = len(p)
    q_high = np.full(n, 1.0 / n)
    q_low = np.full(n, eps)
    q_low[np.argmax(p)] = 1.0 - (n - 1) * eps
    return float(np.sum(p * np.log(q_high / q_low)))


@pytest.mark.parametrize("size", [2, 256, 2048, 4096])
@pytest.mark.parametrize("spread", [0.1, 1.0, 5.0, 30.0])
def test_self_uncertainty_matches_float64_definition(size, spread):
    rng = np.random.default_rng(size + int(spread * 10))
    logits = rng.normal(scale=spread, size=(6, size)).astype(np.float32)
    got = self_uncertainty(torch.from_numpy(logits))
    assert got.shape == (6,) and got.dtype == torch.float32
    want = [reference_u(row) for row in logits]
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=2e-5)


def test_self_uncertainty_reduces_last_dimension_of_any_leading_shape():
    logits = torch.randn(2, 3, 5, 64)
    got = self_uncertainty(logits)
    assert got.shape == (2, 3, 5)
    torch.testing.assert_close(got[1, 2, 4], self_uncertainty(logits[1, 2, 4]))


def test_one_hot_and_uniform_ends_for_256():
    n = 256
    one_hot = torch.full((n,), -1e4)
    one_hot[17] = 0.0
    uniform = torch.zeros(n)
    assert self_uncertainty(one_hot).item() == pytest.approx(-math.log(n) - math.log(1 - (n - 1) * EPS), abs=1e-5)
    assert self_uncertainty(one_hot).item() == pytest.approx(-5.545, abs=1e-3)
    expected_uniform = -math.log(n) - math.log(1 - (n - 1) * EPS) / n + ((n - 1) / n) * math.log(1 / EPS)
    assert self_uncertainty(uniform).item() == pytest.approx(expected_uniform, abs=1e-4)
    assert self_uncertainty(uniform).item() == pytest.approx(21.98, abs=5e-3)


@settings(max_examples=60, deadline=None)
@given(size=st.integers(2, 4096), pmax=st.lists(st.floats(0.0, 1.0), min_size=2, max_size=6, unique=True))
def test_monotone_decreasing_in_pmax(size, pmax):
    """With the rest of the mass spread evenly, more mass on the argmax means less uncertainty."""
    values = sorted(max(p, 1.0 / size) for p in pmax)
    rows = []
    for p in values:
        rest = (1.0 - p) / (size - 1)
        probs = np.full(size, rest)
        probs[0] = p
        rows.append(np.log(np.maximum(probs, 1e-300)))
    u = self_uncertainty(torch.tensor(np.array(rows), dtype=torch.float64)).numpy()
    for i in range(len(values) - 1):
        if values[i + 1] - values[i] > 1e-9:
            assert u[i + 1] < u[i]


def test_masked_entries_are_left_out_of_the_slice():
    logits = torch.randn(3, 300)
    masked = torch.full((3, 1000), -math.inf)
    masked[:, 100:400] = logits
    for measure in (self_uncertainty, *NORMALIZED_METRICS.values()):
        torch.testing.assert_close(measure(masked), measure(logits))


def test_nan_raises_clear_error():
    logits = torch.randn(4, 10)
    logits[2, 3] = math.nan
    for measure in (self_uncertainty, *NORMALIZED_METRICS.values()):
        with pytest.raises(ValueError, match="NaN"):
            measure(logits)


def test_fully_masked_row_and_bad_eps_raise():
    with pytest.raises(ValueError, match="empty"):
        self_uncertainty(torch.full((2, 5), -math.inf))
    with pytest.raises(ValueError, match="eps"):
        self_uncertainty(torch.zeros(10), eps=0.2)


def test_bf16_logits_are_evaluated_in_float32():
    logits = (torch.randn(8, 4096) * 8).to(torch.bfloat16)
    got = self_uncertainty(logits)
    assert got.dtype == torch.float32
    want = [reference_u(row) for row in logits.float().numpy()]
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=2e-5)


def test_peaked_float32_logits_keep_precision():
    """p_max within 1e-9 of 1: the closed form must not lose 1 − p_max to cancellation."""
    logits = torch.tensor([[25.0, 0.0, 0.0, 0.0]])
    rest = 3 * math.exp(-25.0) / (1 + 3 * math.exp(-25.0))
    want = -math.log(4) - (1 - rest) * math.log1p(-3 * EPS) - rest * math.log(EPS)
    assert self_uncertainty(logits).item() == pytest.approx(want, rel=1e-6)


def _reference_probs(logits):
    p = np.exp(logits - logits.max())
    return p / p.sum()


@pytest.mark.parametrize("size", [2, 256, 4096])
def test_normalized_metrics_match_float64_definitions(size):
    rng = np.random.default_rng(size)
    logits = rng.normal(scale=3.0, size=(5, size))
    t = torch.tensor(logits, dtype=torch.float32)
    p = np.array([_reference_probs(row) for row in logits])
    np.testing.assert_allclose(max_prob_uncertainty(t).numpy(), 1 - p.max(1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(normalized_entropy(t).numpy(), -(p * np.log(p)).sum(1) / np.log(size), rtol=1e-5)
    np.testing.assert_allclose(gini_impurity(t).numpy(), 1 - (p * p).sum(1), rtol=1e-5, atol=1e-6)
    kl_uniform = (np.log(1 / size) - np.log(p)).mean(1)
    np.testing.assert_allclose(self_certainty_uncertainty(t).numpy(), np.exp(-kl_uniform), rtol=1e-4)


def test_normalized_metrics_ends():
    n = 64
    uniform, one_hot = torch.zeros(n), torch.full((n,), -200.0)
    one_hot[0] = 0.0
    assert max_prob_uncertainty(uniform).item() == pytest.approx(1 - 1 / n)
    assert normalized_entropy(uniform).item() == pytest.approx(1.0)
    assert gini_impurity(uniform).item() == pytest.approx(1 - 1 / n)
    assert self_certainty_uncertainty(uniform).item() == pytest.approx(1.0)
    for measure in NORMALIZED_METRICS.values():
        assert 0.0 <= measure(one_hot).item() < 1e-6
        values = measure(torch.randn(10, n) * 4)
        assert values.min() >= 0.0 and values.max() <= 1.0


@pytest.mark.parametrize("top", [None, 64, 1])
def test_a_top_k_slice_gives_the_authors_openvla_uncertainty(top):
    """SCALE's OpenVLA code: softmax over the action ids, the top-K renormalised, Σ p·log(q_high/q_low) over K."""
    logits = 4 * torch.randn(3, 300, generator=torch.Generator().manual_seed(5))
    vocab = VocabSlice("action", 40, 296, top=top)
    k = top or 256
    probs = torch.softmax(logits[:, 40:296].double(), -1)
    top_probs, _ = probs.topk(k, -1)
    p = top_probs / top_probs.sum(-1, keepdim=True)
    q_low = torch.full((k,), 1e-12, dtype=torch.float64)
    q_low[0] = 1 - (k - 1) * 1e-12
    expected = (p * torch.log((1 / k) / q_low)).sum(-1)
    restricted = vocab.restrict(logits)
    assert restricted.shape == (3, 256) and int((restricted > -torch.inf).sum(-1)[0]) == k
    torch.testing.assert_close(self_uncertainty(restricted.double(), 1e-12), expected, atol=1e-9, rtol=1e-9)
