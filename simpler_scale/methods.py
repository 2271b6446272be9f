"""Decoding methods: greedy, the sampling baselines, SCALE and its ablations, behind one interface.

A policy never implements a method. It writes its token loop once, as a ``generate(choose)`` callable that runs
the vision tower and the LM and asks ``choose(position, logits, vocab)`` for every generated token; the method
decides γ for the vision tower, the token at each position, and folds the step's uncertainty afterwards:

    tokens, trace = method.decode(generate, attention)

``position`` counts the action positions of one model call (0, 1, …); ``vocab`` is the position's
``VocabSlice``, or ``None`` for structural tokens (a format prefix, a terminator) that are always taken greedily
and not traced. Greedy choices are unconstrained over the full vocabulary, as the original models' ``generate``
does; sampling and every uncertainty see only the position's slice.

``sampled_positions`` (per backbone, e.g. 3 for SpatialVLA, 5 for π0-FAST) is how many leading positions the
sampling methods draw; later positions are greedy, and the step uncertainty is the mean over those leading
positions. ``None`` means every position.
"""

from __future__ import annotations

import contextlib
import inspect
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch

from simpler_scale.attention import AttentionTemperature
from simpler_scale.decoding import adaptive_temperature, sample_temperature, sample_top_k, sample_top_p
from simpler_scale.scale import AttentionController
from simpler_scale.uncertainty import DEFAULT_EPS, NORMALIZED_METRICS, self_uncertainty
from simpler_scale.vocab import VocabSlice

Chooser = Callable[[int, torch.Tensor, VocabSlice | None], int]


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
    """Everything one model call decided: what the recorder draws and the results summarise."""

    gamma: float  # vision temperature applied during this call
    tokens: list[TokenTrace] = field(default_factory=list)
    u: float | None = None  # step uncertainty u_t
    ema: float | None = None  # ū_t after this step
    delta: float | None = None  # Δu_t = u_t − ū_{t−1}
    probe: StepTrace | None = None  # the two-step oracle's γ = 1 pass


class MethodError(ValueError):
    """A method name or parameter that does not exist."""


class DecodingMethod:
    """Base: greedy decoding with uncertainty tracing. Subclasses override ``_draw`` and/or the γ policy."""

    name: ClassVar[str] = ""
    samples: ClassVar[bool] = False
    adapts_attention: ClassVar[bool] = False

    def __init__(
        self,
        *,
        sampled_positions: int | None = None,
        eps: float = DEFAULT_EPS,
        kappa: float = 2.0,
        alpha: float = 0.8,
        sensitivity: float = 0.3,
        signal: str = "delta",
    ):
        if sampled_positions is not None and sampled_positions < 1:
            raise MethodError(f"sampled_positions must be >= 1 or None, got {sampled_positions}")
        self.sampled_positions = sampled_positions
        self.eps = eps
        # Every method tracks ū and Δu so traces are comparable; only adapting methods apply the γ it proposes.
        self.controller = AttentionController(kappa=kappa, alpha=alpha, sensitivity=sensitivity, signal=signal)
        self.generator = torch.Generator()
        self.reset()

    def reset(self, seed: int = 0) -> None:
        """Starts an episode: clears the uncertainty history and reseeds the sampler."""
        self.controller.reset()
        self.generator.manual_seed(seed)

    def vision_temperature(self) -> float:
        return self.controller.gamma if self.adapts_attention else 1.0

    def is_active(self, position: int) -> bool:
        return self.sampled_positions is None or position < self.sampled_positions

    def _draw(self, logits: torch.Tensor, u: torch.Tensor) -> tuple[int, float]:
        """Chooses an index into the slice logits; returns it with the temperature used."""
        raise NotImplementedError

    def _chooser(self, trace: StepTrace, sample: bool) -> Chooser:
        def choose(position: int, logits: torch.Tensor, vocab: VocabSlice | None) -> int:
            if logits.ndim != 1:
                raise ValueError(f"choose() takes one position's logits (V,), got shape {tuple(logits.shape)}")
            if vocab is None:
                return int(logits.argmax())
            restricted = vocab.restrict(logits)
            u = self_uncertainty(restricted, self.eps)
            active = self.is_active(position)
            tau = None
            if sample and active:
                index, tau = self._draw(restricted, u)
                token = int(vocab.to_vocab_id(index))
            else:
                token = int(logits.argmax())
            p_max = float(torch.softmax(restricted.double(), -1).max())
            trace.tokens.append(TokenTrace(position, vocab.factor, token, float(u), tau, active, p_max))
            return token

        return choose

    def _run(self, generate: Callable[[Chooser], Any], attention: AttentionTemperature | None, gamma: float,
             sample: bool) -> tuple[Any, StepTrace]:
        trace = StepTrace(gamma=gamma)
        chooser = self._chooser(trace, sample)
        with attention.applied(gamma) if attention is not None else contextlib.nullcontext():
            return generate(chooser), trace

    @staticmethod
    def _step_uncertainties(trace: StepTrace) -> list[float]:
        return [t.u for t in trace.tokens if t.active]

    def decode(self, generate: Callable[[Chooser], Any], attention: AttentionTemperature | None = None
               ) -> tuple[Any, StepTrace]:
        result, trace = self._run(generate, attention, self.vision_temperature(), self.samples)
        self._fold(trace, self._step_uncertainties(trace))
        return result, trace

    def _fold(self, trace: StepTrace, uncertainties: list[float]) -> None:
        if not uncertainties:
            return  # a call with no action token (e.g. a chunk that failed to start) leaves the history alone
        signal = self.controller.update(uncertainties)
        trace.u, trace.ema, trace.delta = signal.u, signal.ema, signal.delta


class Greedy(DecodingMethod):
    """Argmax over the full vocabulary at every position (the models' own ``generate``)."""

    name = "greedy"


class TemperatureSampling(DecodingMethod):
    name = "sampling"
    samples = True

    def __init__(self, *, temperature: float = 1.0, **common: Any):
        self.temperature = temperature
        super().__init__(**common)

    def _draw(self, logits, u):
        return int(sample_temperature(logits, self.temperature, self.generator)), self.temperature


class TopKSampling(DecodingMethod):
    name = "topk"
    samples = True

    def __init__(self, *, k: int = 40, temperature: float = 0.7, **common: Any):
        self.k, self.temperature = k, temperature
        super().__init__(**common)

    def _draw(self, logits, u):
        return int(sample_top_k(logits, self.k, self.temperature, self.generator)), self.temperature


class TopPSampling(DecodingMethod):
    name = "topp"
    samples = True

    def __init__(self, *, p: float = 0.9, temperature: float = 1.0, **common: Any):
        self.p, self.temperature = p, temperature
        super().__init__(**common)

    def _draw(self, logits, u):
        return int(sample_top_p(logits, self.p, self.temperature, self.generator)), self.temperature


class Scale(DecodingMethod):
    """SCALE: τ^k = T0·σ(u^k) sampling on the active positions and γ_t from the uncertainty history.

    ``metric`` replaces σ(u) in the temperature by one of the normalised measures of
    ``simpler_scale.uncertainty.NORMALIZED_METRICS`` (the paper's metric ablation); γ still follows u.
    """

    name = "scale"
    samples = True
    adapts_attention = True

    def __init__(self, *, T0: float = 0.3, metric: str | None = None, **common: Any):
        if metric is not None and metric not in NORMALIZED_METRICS:
            raise MethodError(f"unknown uncertainty metric {metric!r}; choose from {', '.join(NORMALIZED_METRICS)}")
        self.T0, self.metric = T0, metric
        super().__init__(**common)

    def _draw(self, logits, u):
        if self.metric is None:
            tau = float(adaptive_temperature(u, self.T0))
        else:
            tau = float(self.T0 * NORMALIZED_METRICS[self.metric](logits))
        return int(sample_temperature(logits, tau, self.generator)), tau


class ScaleDecodingOnly(Scale):
    """Ablation: adaptive action decoding only; the vision tower keeps γ = 1."""

    name = "scale-decoding"
    adapts_attention = False


class ScaleVisualOnly(Scale):
    """Ablation: adaptive visual attention only; every token is greedy."""

    name = "scale-visual"
    samples = False


class ScaleInstant(Scale):
    """Ablation: γ_t = κ^tanh(s·u_{t−1}), the instantaneous uncertainty in place of its deviation."""

    name = "scale-instant"

    def __init__(self, **params: Any):
        super().__init__(**{**params, "signal": "instant"})


class ScaleSign(Scale):
    """Ablation: fixed sign switching, γ_t = κ^sign(u_{t−1})."""

    name = "scale-sign"

    def __init__(self, **params: Any):
        super().__init__(**{**params, "signal": "sign"})


class TwoStep(Scale):
    """Oracle: a greedy probe pass at γ = 1 measures the current u_t, then the executed pass runs at
    γ_t = κ^tanh(s·(u_t − ū_{t−1})). The probe's u_t (γ-free) is what the EMA folds, so ū stays a γ = 1 baseline.
    Twice the model calls of SCALE per step."""

    name = "two-step"

    def decode(self, generate, attention=None):
        _, probe = self._run(generate, None, 1.0, sample=False)
        uncertainties = self._step_uncertainties(probe)
        gamma = self.controller.preview(uncertainties) if uncertainties else 1.0
        result, trace = self._run(generate, attention, gamma, self.samples)
        self._fold(probe, uncertainties)
        trace.u, trace.ema, trace.delta, trace.probe = probe.u, probe.ema, probe.delta, probe
        return result, trace


METHODS: dict[str, type[DecodingMethod]] = {
    cls.name: cls
    for cls in (Greedy, TemperatureSampling, TopKSampling, TopPSampling, Scale, ScaleDecodingOnly, ScaleVisualOnly,
                ScaleInstant, ScaleSign, TwoStep)
}
METRIC_PREFIX = "scale-metric="


def method_names() -> list[str]:
    """Every name ``build_method`` accepts."""
    return [*METHODS, *(METRIC_PREFIX + m for m in NORMALIZED_METRICS)]


def method_class(name: str) -> type[DecodingMethod]:
    if name.startswith(METRIC_PREFIX):
        return Scale
    if name not in METHODS:
        raise MethodError(f"unknown method {name!r}; choose from {', '.join(method_names())}")
    return METHODS[name]


def method_parameters(name: str) -> set[str]:
    """The keyword parameters a method takes (its own and the shared ones)."""
    names: set[str] = set()
    for cls in method_class(name).__mro__:
        if "__init__" in vars(cls):
            names |= {p for p, v in inspect.signature(cls.__init__).parameters.items()
                      if v.kind is inspect.Parameter.KEYWORD_ONLY}
    if name in ("scale-instant", "scale-sign"):
        names.discard("signal")
    return names


def build_method(name: str, **params: Any) -> DecodingMethod:
    """Builds a method by its CLI name; unknown names or parameters raise ``MethodError`` listing the valid ones."""
    cls = method_class(name)
    if name.startswith(METRIC_PREFIX):
        metric = name.removeprefix(METRIC_PREFIX)
        if metric not in NORMALIZED_METRICS:
            raise MethodError(f"unknown uncertainty metric {metric!r}; choose from {', '.join(NORMALIZED_METRICS)}")
        params = {**params, "metric": metric}
    valid = method_parameters(name)
    unknown = sorted(set(params) - valid)
    if unknown:
        raise MethodError(f"method {name!r} takes no parameter {', '.join(unknown)}; valid: {', '.join(sorted(valid))}")
    method = cls(**params)
    if name.startswith(METRIC_PREFIX):
        method.name = name
    return method
