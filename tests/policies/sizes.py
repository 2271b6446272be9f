"""Model sizes the full-size tests check against the published numbers (no code outside the tests needs them)."""

from __future__ import annotations

from torch import nn

from policies.random_weights import architecture


def parameter_count(model: nn.Module) -> int:
    """Distinct parameters (``parameters()`` yields a tied tensor once); works on the meta device."""
    return sum(parameter.numel() for parameter in model.parameters())


def published_parameter_count(name: str) -> int:
    """Parameters implied by the published index of ``configs/architectures/<name>.yaml``: every tensor is stored in
    bfloat16 (2 bytes)."""
    return architecture(name)["published_total_bytes"] // 2
