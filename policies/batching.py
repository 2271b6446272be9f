"""Left padding for batched prefill + token-by-token decoding, shared by the autoregressive backbones.

B prompts of different lengths are left-padded to one length. Padding columns are masked out as keys (the dtype's
minimum added to their scores, so they get exactly zero weight) and each sample keeps its own positions, so a
sample's logits are those of its own unbatched call. A padding query attends only to itself (its output is never
read; an all-masked row would be NaN).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch


@dataclass
class LeftPadding:
    padding: torch.Tensor  # (B, K) bool: key columns that are padding
    next_positions: torch.Tensor  # (B,) each sample's position for its next token

    @classmethod
    def of(cls, lengths: torch.Tensor, first_position: int) -> tuple[LeftPadding, torch.Tensor]:
        """The state after a prefill of prompts with these ``lengths``, and the prefill's (B, L) positions
        (``first_position`` at each sample's first real token)."""
        length = int(lengths.max())
        offsets = (length - lengths)[:, None]
        columns = torch.arange(length, device=lengths.device)[None]
        positions = (columns - offsets + first_position).clamp_min(first_position)
        return cls(columns < offsets, lengths + first_position), positions

    def key_mask(self, dtype: torch.dtype) -> torch.Tensor:
        """(B, 1, 1, K) additive mask: 0 where a key may be attended, the dtype's minimum on padding."""
        blocked = torch.full((), torch.finfo(dtype).min, dtype=dtype, device=self.padding.device)
        return torch.where(self.padding, blocked, torch.zeros((), dtype=dtype, device=self.padding.device))[:, None,
                                                                                                            None]

    def prefill_mask(self, dtype: torch.dtype) -> torch.Tensor:
        """(B, 1, L, L) bidirectional mask over the padded prompts."""
        length = self.padding.shape[1]
        mask = self.key_mask(dtype).expand(-1, -1, length, -1).clone()
        diagonal = torch.arange(length, device=mask.device)
        mask[..., diagonal, diagonal] = 0.0
        return mask

    def step(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Appends one token per sample: its (B, 1) positions and the (B, 1, 1, K) mask (None without padding)."""
        self.padding = torch.nn.functional.pad(self.padding, (0, 1), value=False)
        positions = self.next_positions[:, None]
        self.next_positions = self.next_positions + 1
        return positions, self.key_mask(dtype) if self.padding.any() else None

    @property
    def any(self) -> bool:
        return bool(self.padding.any())


@dataclass
class Generation:
    """One batched generation: the model's KV cache and the prompts' padding."""

    cache: Any  # a transformers Cache
    padding: LeftPadding
