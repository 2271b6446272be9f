"""Vision-attention temperature and attention maps for transformers attention modules.

Works on any module that projects its queries with a ``q_proj`` submodule and keeps its softmax scale in a float
attribute ``scale`` (transformers' ``SiglipAttention`` does, under eager, sdpa and flash alike). The temperature of
sample b is applied by scaling its queries by 1/γ_b as ``q_proj`` returns them: softmax((q/γ_b)·kᵀ·scale) is
softmax(QKᵀ/(√d·γ_b)) whatever kernel runs, and the episodes of one batch can each have their own γ.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch
from torch import nn


class AttentionTemperature:
    """Applies softmax(QKᵀ/(√d·γ_b)) to sample b on every given module for the duration of ``with applied(γ):``.

    ``γ`` is one float for every sample or one per sample of the batch (its first dimension). γ > 1 flattens
    attention (broader looking), γ < 1 sharpens it. Where every γ is 1 nothing is touched, so the model is
    bit-identical to an unpatched one (a sample with γ = 1 in a mixed batch is multiplied by exactly 1.0); on exit,
    normal or by exception, the hooks are removed.
    """

    def __init__(self, modules: Sequence[nn.Module]):
        modules = list(modules)
        if not modules:
            raise ValueError("no attention modules were given")
        for module in modules:
            if not isinstance(getattr(module, "scale", None), float) or not isinstance(
                    getattr(module, "q_proj", None), nn.Module):
                raise TypeError(f"{type(module).__name__} has no query projection 'q_proj' and float 'scale' to "
                                f"temper")
        self.modules = modules

    def __len__(self) -> int:
        return len(self.modules)

    @contextmanager
    def applied(self, gamma: float | Sequence[float]) -> Iterator[None]:
        gammas = torch.as_tensor([gamma] if isinstance(gamma, int | float) else list(gamma), dtype=torch.float64)
        if gammas.ndim != 1 or not len(gammas) or not (gammas > 0).all():
            raise ValueError(f"attention temperatures must be positive, got {gamma}")
        if (gammas == 1.0).all():
            yield
            return
        factors = (1.0 / gammas).float()
        shared = isinstance(gamma, int | float)

        def temper(_module: nn.Module, _args: tuple, queries: torch.Tensor) -> torch.Tensor:
            if not shared and queries.shape[0] != len(factors):
                raise ValueError(f"{len(factors)} attention temperatures for a batch of {queries.shape[0]}")
            factor = factors.to(queries.device, queries.dtype)
            return queries * (factor if shared else factor.view(-1, *[1] * (queries.ndim - 1)))

        handles = []
        try:
            for module in self.modules:
                handles.append(module.q_proj.register_forward_hook(temper))
            yield
        finally:
            for handle in handles:
                handle.remove()


class AttentionMapCapture:
    """Records, on each forward of one attention module, the mean attention each token receives.

    Fused kernels (sdpa) return no weights, so the map is recomputed from the module's own q/k projections (with the
    temperature's query scaling, so γ is included) and its ``scale``: softmax(QKᵀ·scale) averaged over heads and queries → (batch, tokens).
    Use as a context manager; ``latest`` holds the last map (float32, on CPU).
    """

    def __init__(self, module: nn.Module):
        for name in ("q_proj", "k_proj", "num_heads", "head_dim", "scale"):
            if not hasattr(module, name):
                raise TypeError(f"{type(module).__name__} has no '{name}'; cannot recompute its attention")
        self.module = module
        self.latest: torch.Tensor | None = None
        self._handle = None

    def _hook(self, module: nn.Module, args: tuple, kwargs: dict, output: object) -> None:
        hidden = args[0] if args else kwargs["hidden_states"]
        with torch.no_grad():
            batch, tokens, _ = hidden.shape
            shape = (batch, tokens, module.num_heads, module.head_dim)
            q = module.q_proj(hidden).view(shape).transpose(1, 2).float()
            k = module.k_proj(hidden).view(shape).transpose(1, 2).float()
            weights = torch.softmax(q @ k.transpose(-1, -2) * module.scale, dim=-1)
            self.latest = weights.mean(dim=(1, 2)).cpu()

    def __enter__(self) -> AttentionMapCapture:
        self._handle = self.module.register_forward_hook(self._hook, with_kwargs=True)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._handle is not None:
            self._handle.remove()
            self._handle = None
