"""The SCALE step controller against a hand-computed trace and against the authors' per-dimension formulation."""

import math

import numpy as np
import pytest

from simpler_scale.core.controller import AttentionController


def test_hand_computed_five_step_trace():
    """u = 1, 2, 0.5, 3, 3 with α = 0.8, κ = 2, s = 0.3 (by hand):
    t=1: ū=1 (seeded), no Δ, γ2=1            t=2: Δ=2−1=1,      ū=0.8·1+0.2·2=1.2,      γ3=2^tanh(0.3)
    t=3: Δ=0.5−1.2=−0.7, ū=1.06, γ4=2^tanh(−0.21)   t=4: Δ=3−1.06=1.94, ū=1.448, γ5=2^tanh(0.582)
    t=5: Δ=3−1.448=1.552, ū=1.7584, γ6=2^tanh(0.4656)"""
    controller = AttentionController(kappa=2.0, alpha=0.8, sensitivity=0.3)
    expected = [  # (Δ, ū, γ_next)
        (None, 1.0, 1.0),
        (1.0, 1.2, 1.2237531831),
        (-0.7, 1.06, 0.8663569735),
        (1.94, 1.448, 1.4380537014),
        (1.552, 1.7584, 1.3515710481),
    ]
    assert controller.gamma == 1.0
    for u, (delta, ema, gamma) in zip([1.0, 2.0, 0.5, 3.0, 3.0], expected, strict=True):
        signal = controller.update([u - 0.5, u + 0.5])  # the step uncertainty is the mean of its tokens
        assert signal.u == pytest.approx(u)
        assert signal.delta == (None if delta is None else pytest.approx(delta))
        assert signal.ema == pytest.approx(ema)
        assert controller.gamma == signal.gamma_next == pytest.approx(gamma, abs=1e-9)


def authors_gammas(token_us: list[list[float]], kappa=2.0, alpha=0.8, s=0.3) -> list[float]:
    """γ per step as snumprlab/scale's predict_action computes it (state [ema_u, last_u] per action dimension)."""
    dims = len(token_us[0])
    ema, last, gammas = [0.0] * dims, [0.0] * dims, []
    for new in token_us:
        if all(v == 0.0 for v in ema):
            gammas.append(1.0)
            ema, last = list(new), list(new)
        else:
            gammas.append(kappa ** np.tanh(s * np.mean([last[i] - ema[i] for i in range(dims)])))
            ema = [alpha * ema[i] + (1 - alpha) * last[i] for i in range(dims)]
            last = list(new)
    return gammas


def test_matches_the_authors_formulation():
    rng = np.random.default_rng(0)
    token_us = rng.uniform(-3, 20, size=(30, 7)).tolist()
    controller = AttentionController(kappa=2.0, alpha=0.8, sensitivity=0.3)
    ours = []
    for us in token_us:
        ours.append(controller.gamma)
        controller.update(us)
    np.testing.assert_allclose(ours, authors_gammas(token_us), rtol=1e-12)


def test_gamma_is_bounded_by_kappa_and_reset_restarts_warm_up():
    controller = AttentionController(kappa=2.0, alpha=0.5, sensitivity=1.0)
    for u in [0.0, 1e6, -1e6, 1e6]:
        controller.update([u])
        assert 0.5 <= controller.gamma <= 2.0
    controller.reset()
    assert controller.gamma == 1.0 and controller.ema is None
    controller.update([5.0])
    assert controller.gamma == 1.0


def test_ablation_signals():
    instant = AttentionController(signal="instant", sensitivity=0.3)
    sign = AttentionController(signal="sign")
    for controller in (instant, sign):
        controller.update([4.0])
        assert controller.gamma == 1.0  # the same two-step warm-up
    instant.update([2.0])
    assert instant.gamma == pytest.approx(2 ** math.tanh(0.6))
    sign.update([-0.1])
    assert sign.gamma == 0.5
    sign.update([3.0])
    assert sign.gamma == 2.0


def test_preview_does_not_change_state():
    controller = AttentionController()
    assert controller.preview([3.0]) == 1.0
    controller.update([1.0])
    assert controller.preview([3.0]) == pytest.approx(2 ** math.tanh(0.3 * 2.0))
    assert controller.ema == 1.0 and controller.steps == 1


def test_invalid_parameters_and_inputs():
    with pytest.raises(ValueError, match="kappa"):
        AttentionController(kappa=0.5)
    with pytest.raises(ValueError, match="signal"):
        AttentionController(signal="nope")
    with pytest.raises(ValueError, match="at least one"):
        AttentionController().update([])
    with pytest.raises(ValueError, match="finite"):
        AttentionController().update([math.nan])
