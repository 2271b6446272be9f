"""Token-level uncertainty measures over one generated position's logits.

Every function reduces the last dimension: the logits of one position restricted to its vocabulary slice (see
``simpler_scale.core.vocab``). ``-inf`` entries are masked tokens and are left out of the slice (they do not count in |V|);
NaN raises. Evaluation runs in float64 (the slices are at most a few thousand entries, so this is free, and u's
sensitivity to log p_max is |log ε| ≈ 28); results come back in the input's dtype promoted to at least float32.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import torch

DEFAULT_EPS = 1e-12


def _over_slice(measure: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
    """Validates the logits, evaluates ``measure(logits64, valid, size, ...)``, returns the input's float dtype."""

    @functools.wraps(measure)
    def wrapper(logits: torch.Tensor, *args: float, **kwargs: float) -> torch.Tensor:
        if logits.ndim == 0 or logits.shape[-1] == 0:
            raise ValueError("logits need a non-empty last dimension (the vocabulary slice)")
        if not logits.is_floating_point():
            raise TypeError(f"logits must be floating point, got {logits.dtype}")
        wide = logits.to(torch.float64)
        if torch.isnan(wide).any():
            raise ValueError("logits contain NaN: the model's forward pass has diverged")
        if (wide == math.inf).any():
            raise ValueError("logits contain +inf")
        valid = wide > -math.inf
        size = valid.sum(-1)
        if (size == 0).any():
            raise ValueError("a position has every logit masked (-inf): its vocabulary slice is empty")
        result = measure(wide, valid, size.to(torch.float64), *args, **kwargs)
        return result.to(torch.promote_types(logits.dtype, torch.float32))

    return wrapper


def _log_pmax(logits: torch.Tensor) -> torch.Tensor:
    return logits.amax(-1) - torch.logsumexp(logits, -1)


def _probs_and_log_probs(logits: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    log_p = torch.where(valid, torch.log_softmax(logits, -1), 0.0)  # masked entries contribute nothing
    return torch.where(valid, log_p.exp(), 0.0), log_p


@_over_slice
def self_uncertainty(logits, valid, size, eps: float = DEFAULT_EPS) -> torch.Tensor:
    """SCALE's self-uncertainty u = KL(p‖q_low) − KL(p‖q_high) = Σ_x p(x)·log(q_high(x)/q_low(x)).

    p = softmax over the slice; q_high = 1/|V| (full ambiguity); q_low puts 1 − (|V|−1)·ε on the argmax and ε on every
    other token (full certainty, smoothed). This q_low follows the authors' released code; the paper writes
    ε/(|V|−1) for the off-argmax mass, which with ε = 1e-12 would shift u by up to log(|V|−1).

    Because q_high is constant and q_low takes only two values, the sum has the closed form
        u = −log|V| − p_max·log(1 − (|V|−1)ε) − (1 − p_max)·log ε,
    evaluated with log-sum-exp, log1p and expm1 so that no log 0 occurs and p_max ≈ 1 keeps full precision.
    Natural log. Ranges from −log|V| − log(1−(|V|−1)ε) (one-hot p) to about ((|V|−1)/|V|)·log(1/ε) − log|V|
    (uniform p). Call as ``self_uncertainty(logits, eps=1e-12)``.
    """
    if eps <= 0 or ((size - 1) * eps >= 1).any():
        raise ValueError(f"eps={eps} must be positive and below 1/(|V|-1)")
    log_pmax = _log_pmax(logits)
    rest = -torch.expm1(log_pmax)  # 1 − p_max without cancellation
    return -size.log() - log_pmax.exp() * torch.log1p(-(size - 1) * eps) - rest * math.log(eps)


@_over_slice
def max_prob_uncertainty(logits, valid, size) -> torch.Tensor:
    """1 − p_max, in [0, 1 − 1/|V|]."""
    return -torch.expm1(_log_pmax(logits))


@_over_slice
def normalized_entropy(logits, valid, size) -> torch.Tensor:
    """Shannon entropy divided by log|V|, in [0, 1] (0 for a single-token slice)."""
    p, log_p = _probs_and_log_probs(logits, valid)
    entropy = -(p * log_p).sum(-1)
    return torch.where(size > 1, entropy / size.log().clamp_min(1e-300), 0.0)


@_over_slice
def gini_impurity(logits, valid, size) -> torch.Tensor:
    """1 − Σ p², in [0, 1 − 1/|V|]."""
    p, _ = _probs_and_log_probs(logits, valid)
    return 1.0 - (p * p).sum(-1)


@_over_slice
def self_certainty_uncertainty(logits, valid, size) -> torch.Tensor:
    """exp(−KL(U‖p)), in (0, 1]: 1 for a uniform p, → 0 as p concentrates (KL(U‖p) is "self-certainty")."""
    _, log_p = _probs_and_log_probs(logits, valid)
    kl = -size.log() - log_p.sum(-1) / size
    return torch.exp(-kl.clamp_min(0.0))


NORMALIZED_METRICS = {
    "pmax": max_prob_uncertainty,
    "entropy": normalized_entropy,
    "gini": gini_impurity,
    "selfcertainty": self_certainty_uncertainty,
}
"""The paper's alternative uncertainty measures, each in [0, 1], higher = more uncertain."""
