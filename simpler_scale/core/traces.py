"""What one model call decided and what one env step executed: the records every layer above the core reads.

``TokenTrace`` / ``StepTrace`` are written by the methods while a policy decodes; ``StepRecord`` pairs a step's trace
with the executed action and the env's flags; ``episode_statistics`` is the one place an episode's uncertainty
summary (the row columns ``u_mean`` … ``model_calls``) is computed from them. Plain data: no torch, so the results
and the analysis read them without importing a model.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class TokenTrace:
    position: int
    factor: str
    token_id: int
    u: float  # self-uncertainty over the position's slice
    tau: float | None  # sampling temperature; None when the token was taken greedily
    active: bool  # inside ``sampled_positions``: counted in the step uncertainty
    p_max: float  # top-1 probability over the position's slice


@dataclass
class StepTrace:
    """Everything one model call decided for one episode: what the recorder draws and the results summarise."""

    gamma: float  # vision temperature applied during this call
    tokens: list[TokenTrace] = field(default_factory=list)
    u: float | None = None  # step uncertainty u_t
    ema: float | None = None  # ū_t after this step
    delta: float | None = None  # Δu_t = u_t − ū_{t−1}
    probe: StepTrace | None = None  # the two-step oracle's γ = 1 pass


@dataclass
class StepRecord:
    """One executed env step of an episode."""

    step: int  # 0-based env step index
    trace: StepTrace | None  # the model call that produced this step's action; None when served from a queue
    action: np.ndarray  # (7,) executed env action
    info: dict  # asdict(envs.StepInfo)


def p_max_mean(traces: Iterable[StepTrace | None]) -> float | None:
    """The episode's mean top-1 probability over the active tokens of its model calls (the paper's confidence
    measure); None when no call traced an active token (e.g. the scripted expert)."""
    values = [token.p_max for trace in traces if trace is not None for token in trace.tokens if token.active]
    return float(np.mean(values)) if values else None


def episode_statistics(steps: Sequence[StepRecord]) -> dict[str, float | int | None]:
    """An episode's uncertainty summary over the steps that made a model call: ``u_mean``, ``u_max``,
    ``gamma_mean``, ``p_max_mean`` (None where nothing was traced) and ``model_calls``."""
    traces = [s.trace for s in steps if s.trace is not None]
    us = [t.u for t in traces if t.u is not None]
    return {
        "u_mean": float(np.mean(us)) if us else None,
        "u_max": float(np.max(us)) if us else None,
        "gamma_mean": float(np.mean([t.gamma for t in traces])) if traces else None,
        "p_max_mean": p_max_mean(traces),
        "model_calls": len(traces),
    }
