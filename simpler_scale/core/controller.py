"""SCALE's adaptive visual attention: the step controller that turns step uncertainty into γ.

Per control step t the policy reports the token uncertainties u^k of the step; the controller keeps
    u_t = mean_k u^k,   ū_t = α·ū_{t−1} + (1−α)·u_t   (ū_1 = u_1),   Δu_t = u_t − ū_{t−1},
and gives the vision temperature of the next step
    γ_{t+1} = κ^tanh(s·Δu_t)      ∈ (1/κ, κ).
As in the authors' code, γ = 1 on the first two control steps (no deviation exists before the second one).
s is the "attention sensitivity" of the authors' released config (0.3); s = 1 is the paper's written formula.
The ablation signals replace s·Δu_t by s·u_t ("instant") or replace tanh(·) by sign(u_t) ("sign").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

SIGNALS = ("delta", "instant", "sign")

KAPPA, ALPHA, SENSITIVITY = 2.0, 0.8, 0.3
"""The controller's defaults, the authors' released config: written here only. The decoding methods take them as
their own defaults (``simpler_scale.core.methods``), and the run config's ``scale`` section is filled from those, so a
backbone's YAML repeats one only where the backbone differs (π0-FAST's alpha)."""


@dataclass(frozen=True)
class StepSignal:
    """What one control step folded into the controller."""

    u: float  # step uncertainty u_t
    ema: float  # ū_t after the update
    delta: float | None  # Δu_t = u_t − ū_{t−1}; None on the first step
    gamma_next: float  # γ_{t+1}


class AttentionController:
    """One per episode: call ``reset()`` at the start, read ``gamma`` before a step, ``update()`` after it."""

    def __init__(self, kappa: float = KAPPA, alpha: float = ALPHA, sensitivity: float = SENSITIVITY,
                 signal: str = "delta"):
        if kappa < 1.0:
            raise ValueError(f"kappa must be >= 1 (gamma lies in (1/kappa, kappa)), got {kappa}")
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
        if signal not in SIGNALS:
            raise ValueError(f"unknown signal {signal!r}; choose from {', '.join(SIGNALS)}")
        self.kappa, self.alpha, self.sensitivity, self.signal = kappa, alpha, sensitivity, signal
        self.reset()

    def reset(self) -> None:
        self.steps = 0
        self.ema: float | None = None
        self.gamma = 1.0

    def _gamma_from(self, u: float, delta: float | None) -> float:
        if self.signal == "sign":
            return self.kappa ** float(math.copysign(1.0, u) if u != 0 else 0.0)
        x = u if self.signal == "instant" else delta
        return self.kappa ** math.tanh(self.sensitivity * x)

    def preview(self, token_uncertainties: Sequence[float]) -> float:
        """γ this step would get if its uncertainty were already known (the two-step oracle's probe)."""
        u = _mean(token_uncertainties)
        if self.ema is None:
            return 1.0
        return self._gamma_from(u, u - self.ema)

    def update(self, token_uncertainties: Sequence[float]) -> StepSignal:
        u = _mean(token_uncertainties)
        delta = None if self.ema is None else u - self.ema
        self.ema = u if self.ema is None else self.alpha * self.ema + (1.0 - self.alpha) * u
        self.steps += 1
        self.gamma = 1.0 if self.steps < 2 else self._gamma_from(u, delta)
        return StepSignal(u=u, ema=self.ema, delta=delta, gamma_next=self.gamma)


def _mean(values: Sequence[float]) -> float:
    if len(values) == 0:
        raise ValueError("a control step needs at least one token uncertainty")
    u = math.fsum(values) / len(values)
    if not math.isfinite(u):
        raise ValueError(f"step uncertainty is not finite: {u}")
    return u
