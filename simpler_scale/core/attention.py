"""Vision-attention temperature and attention maps for transformers attention modules.

Works on any module that keeps its softmax scale in a float attribute ``scale`` and projects its queries either with
a ``q_proj`` submodule (transformers' ``SiglipAttention``, under eager, sdpa and flash alike) or with one fused
``qkv`` linear whose output is [q, k, v] on its last dimension (timm's ``Attention``, as OpenVLA's DINOv2 and SigLIP
towers use it). The temperature of sample b is applied, in one way for both, by scaling its queries by 1/γ_b as that
projection returns them (all of ``q_proj``'s output, the first third of ``qkv``'s): softmax((q/γ_b)·kᵀ·scale) is
softmax(QKᵀ/(√d·γ_b)) whatever kernel runs, and the episodes of one batch can each have their own γ.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch
from torch import nn


def query_projection(module: nn.Module) -> tuple[nn.Module, int | None]:
    """The submodule whose output holds ``module``'s queries, and how many leading channels of that output are the
    queries (None: all of it, a ``q_proj``; a fused ``qkv`` linear: the first third). Refuses a module with neither,
    or without a float ``scale``."""
    if isinstance(getattr(module, "scale", None), float):
        if isinstance(getattr(module, "q_proj", None), nn.Module):
            return module.q_proj, None
        qkv = getattr(module, "qkv", None)
        if isinstance(qkv, nn.Linear) and qkv.out_features % 3 == 0:
            return qkv, qkv.out_features // 3
    raise TypeError(f"{type(module).__name__} has no query projection ('q_proj', or a fused 'qkv' linear) and float "
                    f"'scale' to temper")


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
        self.projections = [query_projection(module) for module in modules]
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

        def temper(width: int | None):
            def hook(_module: nn.Module, _args: tuple, output: torch.Tensor) -> torch.Tensor:
                if not shared and output.shape[0] != len(factors):
                    raise ValueError(f"{len(factors)} attention temperatures for a batch of {output.shape[0]}")
                factor = factors.to(output.device, output.dtype)
                factor = factor if shared else factor.view(-1, *[1] * (output.ndim - 1))
                if width is None:
                    return output * factor
                return torch.cat([output[..., :width] * factor, output[..., width:]], -1)

            return hook

        handles = []
        try:
            for projection, width in self.projections:
                handles.append(projection.register_forward_hook(temper(width)))
            yield
        finally:
            for handle in handles:
                handle.remove()


class AttentionMapCapture:
    """Records, on each forward of one attention module, the mean attention each token receives.

    Fused kernels (sdpa) return no weights, so the map is recomputed from the module's own q/k projections
    (``q_proj`` / ``k_proj``, or a fused ``qkv``; with the temperature's query scaling, so γ is included) and its
    ``scale``: softmax(QKᵀ·scale) averaged over heads and queries → (batch, tokens).
    Use as a context manager; ``latest`` holds the last map (float32, on CPU).
    """

    def __init__(self, module: nn.Module):
        fused = isinstance(getattr(module, "qkv", None), nn.Module)
        for name in (("qkv",) if fused else ("q_proj", "k_proj")) + ("num_heads", "head_dim", "scale"):
            if not hasattr(module, name):
                raise TypeError(f"{type(module).__name__} has no '{name}'; cannot recompute its attention")
        self.module = module
        self.fused = fused
        self.latest: torch.Tensor | None = None
        self._handle = None

    def _hook(self, module: nn.Module, args: tuple, kwargs: dict, output: object) -> None:
        hidden = args[0] if args else kwargs["hidden_states"]
        with torch.no_grad():
            batch, tokens, _ = hidden.shape
            shape = (batch, tokens, module.num_heads, module.head_dim)
            if self.fused:  # [q, k, v] on the last dimension; the temperature's hook scales the q third
                q, k, _ = module.qkv(hidden).view(batch, tokens, 3, module.num_heads, module.head_dim).unbind(2)
                q, k = q.transpose(1, 2).float(), k.transpose(1, 2).float()
            else:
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
