"""Token choosers: temperature schedule, support of each sampler, frequencies, determinism under a generator."""

import math

import pytest
import torch

from simpler_scale.core.decoding import (
    MIN_TEMPERATURE,
    adaptive_temperature,
    greedy,
    sample_temperature,
    top_k_logits,
    top_p_logits,
)


def sample_top_k(logits, k, temperature=1.0, generator=None):
    """Top-k sampling as ``TopKSampling`` composes it: the k best kept, then a draw at ``temperature``."""
    return sample_temperature(top_k_logits(logits, k), temperature, generator)


def sample_top_p(logits, p, temperature=1.0, generator=None):
    """Nucleus sampling as ``TopPSampling`` composes it."""
    return sample_temperature(top_p_logits(logits, p), temperature, generator)


def draws(sampler, n=4000, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return torch.stack([sampler(generator) for _ in range(n)])


def test_adaptive_temperature_schedule():
    u = torch.tensor([-50.0, -1.0, 0.0, 1.0, 50.0])
    tau = adaptive_temperature(u, 0.3)
    expected = [0.3 / (1 + math.exp(50)), 0.3 / (1 + math.e), 0.15, 0.3 / (1 + math.exp(-1)), 0.3]
    torch.testing.assert_close(tau, torch.tensor(expected), rtol=1e-6, atol=1e-12)
    assert (tau.diff() > 0).all()


def test_cold_temperature_is_argmax():
    logits = torch.tensor([0.1, 2.0, 1.9, -1.0])
    generator = torch.Generator().manual_seed(0)
    for t in (0.0, MIN_TEMPERATURE / 2):
        assert all(int(sample_temperature(logits, t, generator)) == 1 for _ in range(50))
    assert int(greedy(logits)) == 1


@pytest.mark.parametrize("width", [8243, 257152, 4 * 1024])
def test_greedy_is_torch_argmax_on_wide_rows(width):
    """The block argmax takes the first maximum exactly as torch.argmax does: ties, a maximum in the short last
    block or at the very end, whole-row ties, NaN (counted as the maximum) and a leading batch dimension."""
    logits = torch.randn(8, width, generator=torch.Generator().manual_seed(width)).round(decimals=1)
    logits[1, -1] = 9.0  # the last entry (in the clamped last block when the width is not a block multiple)
    logits[2, [7, width // 2, width - 3]] = 9.0  # ties: the first wins
    logits[3] = 0.0
    logits[4, [width // 3, width - 2]] = math.nan
    logits[5, 1024:2048] = 9.0  # a whole block ties
    assert torch.equal(greedy(logits), logits.argmax(-1))
    assert torch.equal(greedy(logits[:, None]), logits[:, None].argmax(-1))
    assert int(greedy(logits[0])) == int(logits[0].argmax())


def test_temperature_sampling_frequencies_follow_softmax():
    logits = torch.tensor([1.0, 0.0, -1.0, 0.5])
    counts = torch.bincount(draws(lambda g: sample_temperature(logits, 2.0, g), n=20000), minlength=4)
    expected = torch.softmax(logits / 2.0, -1)
    torch.testing.assert_close(counts / counts.sum(), expected, atol=0.015, rtol=0)


def test_per_row_temperatures_in_a_batch():
    logits = torch.tensor([[0.0, 3.0, 2.9], [0.0, 3.0, 2.9]])
    temps = torch.tensor([0.0, 5.0])
    picks = draws(lambda g: sample_temperature(logits, temps, g), n=500)
    assert (picks[:, 0] == 1).all()
    assert set(picks[:, 1].tolist()) == {0, 1, 2}


def test_top_k_never_leaves_the_k_best():
    logits = torch.randn(300, generator=torch.Generator().manual_seed(3))
    best = set(logits.topk(40).indices.tolist())
    picks = draws(lambda g: sample_top_k(logits, 40, 0.7, g), n=3000)
    assert set(picks.tolist()) <= best
    assert len(set(picks.tolist())) > 10  # it does sample, not argmax


def test_top_p_nucleus_hand_example():
    logits = torch.tensor([0.5, 0.3, 0.15, 0.05]).log()
    kept = lambda p: torch.isfinite(top_p_logits(logits, p)).nonzero().flatten().tolist()  # noqa: E731
    assert kept(0.9) == [0, 1, 2]
    assert kept(0.75) == [0, 1]
    assert kept(0.4) == [0]
    assert kept(1.0) == [0, 1, 2, 3]


def test_top_p_never_leaves_the_nucleus():
    logits = torch.randn(500, generator=torch.Generator().manual_seed(5)) * 2
    nucleus = set(torch.isfinite(top_p_logits(logits, 0.9)).nonzero().flatten().tolist())
    probs = torch.softmax(logits, -1)
    assert probs[sorted(nucleus)].sum() >= 0.9
    picks = draws(lambda g: sample_top_p(logits, 0.9, generator=g), n=3000)
    assert set(picks.tolist()) <= nucleus


@pytest.mark.parametrize("sampler", [
    lambda x, g: sample_temperature(x, 1.0, g),
    lambda x, g: sample_top_k(x, 5, 0.7, g),
    lambda x, g: sample_top_p(x, 0.9, generator=g),
])
def test_samplers_are_reproducible_under_a_generator(sampler):
    logits = torch.randn(64, generator=torch.Generator().manual_seed(9))
    first = draws(lambda g: sampler(logits, g), n=200, seed=11)
    again = draws(lambda g: sampler(logits, g), n=200, seed=11)
    other = draws(lambda g: sampler(logits, g), n=200, seed=12)
    assert torch.equal(first, again)
    assert not torch.equal(first, other)


def test_masked_entries_are_never_sampled():
    logits = torch.zeros(10)
    logits[::2] = -math.inf
    assert set(draws(lambda g: sample_temperature(logits, 3.0, g), n=500).tolist()) <= {1, 3, 5, 7, 9}


def test_bad_parameters_raise():
    with pytest.raises(ValueError, match="k >= 1"):
        sample_top_k(torch.zeros(4), 0)
    with pytest.raises(ValueError, match="0 < p"):
        sample_top_p(torch.zeros(4), 1.5)
