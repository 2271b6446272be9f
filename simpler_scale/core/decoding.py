"""Token choosers over a position's slice logits ``(..., |V|)``; each returns slice indices of the leading shape.

Randomness only comes from the explicit ``torch.Generator`` passed in, so a seeded episode is reproducible. A batch
of episodes passes one generator per row: each row then draws exactly what it would draw on its own.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

Generators = torch.Generator | Sequence[torch.Generator] | None

MIN_TEMPERATURE = 1e-3
"""Below this temperature sampling is numerically a one-hot: take the argmax instead (as the authors' code does)."""


ARGMAX_BLOCK = 1024


def greedy(logits: torch.Tensor) -> torch.Tensor:
    """``logits.argmax(-1)``, index for index (the first maximum; NaN counts as the maximum), faster on wide CPU rows.

    torch's CPU argmax is a scalar loop (~2 ns per entry: ~0.5 ms for one 257k-entry PaliGemma row) while ``amax``
    vectorises (~0.1 ns), so wide rows take the block maxima, the first block holding the row maximum, and the
    argmax inside that one block.
    """
    width = logits.shape[-1]
    if logits.device.type != "cpu" or width < 2 * ARGMAX_BLOCK or logits.numel() < 16 * ARGMAX_BLOCK:
        return logits.argmax(-1)
    whole = width - width % ARGMAX_BLOCK
    maxima = logits[..., :whole].unflatten(-1, (-1, ARGMAX_BLOCK)).amax(-1)
    if whole < width:
        maxima = torch.cat([maxima, logits[..., whole:].amax(-1, keepdim=True)], -1)
    start = maxima.argmax(-1, keepdim=True) * ARGMAX_BLOCK
    # The last block may be short: its clamped indices repeat the last entry after its real place, so the first
    # maximum is still found where it is.
    block = (start + torch.arange(ARGMAX_BLOCK, device=logits.device)).clamp_max(width - 1)
    return (start + logits.gather(-1, block).argmax(-1, keepdim=True)).squeeze(-1)


def _sample(logits: torch.Tensor, generator: Generators) -> torch.Tensor:
    """One draw from softmax(logits) per row (row i from ``generator[i]`` when a sequence); -inf is never drawn."""
    flat = logits.reshape(-1, logits.shape[-1]).float()
    probs = torch.softmax(flat, -1)
    if generator is None or isinstance(generator, torch.Generator):
        drawn = torch.multinomial(probs, 1, generator=generator)
    else:
        if len(generator) != len(probs):
            raise ValueError(f"{len(generator)} generators for {len(probs)} rows")
        drawn = torch.cat([torch.multinomial(row, 1, generator=g) for row, g in zip(probs, generator, strict=True)])
    return drawn.reshape(logits.shape[:-1])


def sample_temperature(
    logits: torch.Tensor, temperature: float | torch.Tensor, generator: Generators = None
) -> torch.Tensor:
    """Draws from softmax(logits / t); rows whose t < ``MIN_TEMPERATURE`` take the argmax."""
    t = torch.as_tensor(temperature, dtype=torch.float32, device=logits.device).expand(logits.shape[:-1])
    cold = t < MIN_TEMPERATURE
    drawn = _sample(logits.float() / t.clamp_min(MIN_TEMPERATURE).unsqueeze(-1), generator)
    return torch.where(cold, greedy(logits), drawn)


def top_k_logits(logits: torch.Tensor, k: int) -> torch.Tensor:
    """Keeps the k largest logits of each row (ties at the boundary resolved by ``torch.topk``), masks the rest."""
    if k < 1:
        raise ValueError(f"top-k needs k >= 1, got {k}")
    k = min(k, logits.shape[-1])
    values, indices = logits.topk(k, -1)
    return torch.full_like(logits, -torch.inf).scatter(-1, indices, values)


def top_p_logits(logits: torch.Tensor, p: float) -> torch.Tensor:
    """Keeps the smallest set of most likely tokens whose probability reaches p (always at least the argmax)."""
    if not 0.0 < p <= 1.0:
        raise ValueError(f"top-p needs 0 < p <= 1, got {p}")
    sorted_logits, order = logits.sort(-1, descending=True)
    sorted_probs = torch.softmax(sorted_logits.float(), -1)
    # A token is kept while the mass before it is still below p: the first token reaching p is inside the nucleus.
    keep_sorted = (sorted_probs.cumsum(-1) - sorted_probs) < p
    keep_sorted[..., 0] = True
    keep = torch.zeros_like(keep_sorted).scatter(-1, order, keep_sorted)
    return logits.masked_fill(~keep, -torch.inf)


def adaptive_temperature(signal: torch.Tensor, base_temperature: float) -> torch.Tensor:
    """SCALE's τ = T0·σ(u) (Eq. 4): near-greedy when certain, up to T0 when uncertain."""
    return base_temperature * torch.sigmoid(signal.float())
