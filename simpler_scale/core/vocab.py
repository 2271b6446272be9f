"""Which vocabulary ids one generated position may take.

Autoregressive VLAs share one LM vocabulary between text and action tokens, and some factorise the action vocabulary
(SpatialVLA: translation / rotation / gripper blocks). Uncertainty and sampling must see only the ids that are valid
for the position being decoded, so every policy describes each position with a ``VocabSlice``.
"""

from __future__ import annotations

import torch


class VocabSlice:
    """A contiguous id range ``[start, stop)`` or an arbitrary boolean mask over the vocabulary.

    ``restrict`` maps full-vocabulary logits ``(..., V)`` to slice logits ``(..., |slice|)``; ``to_vocab_id`` maps an
    index into the slice back to the vocabulary id.
    """

    __slots__ = ("_ids", "factor", "start", "stop")

    def __init__(self, factor: str, start: int, stop: int, ids: torch.Tensor | None = None):
        if ids is None and not 0 <= start < stop:
            raise ValueError(f"empty or negative id range [{start}, {stop}) for factor {factor!r}")
        self.factor = factor
        self.start = start
        self.stop = stop
        self._ids = ids

    @classmethod
    def from_range(cls, factor: str, start: int, stop: int) -> VocabSlice:
        return cls(factor, start, stop)

    @classmethod
    def from_mask(cls, factor: str, mask: torch.Tensor) -> VocabSlice:
        mask = torch.as_tensor(mask, dtype=torch.bool)
        if mask.ndim != 1 or not mask.any():
            raise ValueError(f"the mask for factor {factor!r} must be 1-D with at least one True entry")
        ids = mask.nonzero().squeeze(1)
        return cls(factor, int(ids[0]), int(ids[-1]) + 1, ids)

    def __len__(self) -> int:
        return self.stop - self.start if self._ids is None else len(self._ids)

    def __repr__(self) -> str:
        kind = "range" if self._ids is None else f"mask of {len(self)}"
        return f"VocabSlice({self.factor!r}, [{self.start}, {self.stop}), {kind})"

    def restrict(self, logits: torch.Tensor) -> torch.Tensor:
        if logits.shape[-1] < self.stop:
            raise ValueError(f"logits have {logits.shape[-1]} entries, {self!r} needs at least {self.stop}")
        if self._ids is None:
            return logits[..., self.start : self.stop]
        return logits.index_select(-1, self._ids.to(logits.device))

    def to_vocab_id(self, index: torch.Tensor | int) -> torch.Tensor | int:
        if self._ids is None:
            return index + self.start
        if isinstance(index, int):
            return int(self._ids[index])
        return self._ids.to(index.device)[index]

    def contains(self, vocab_id: int) -> bool:
        if self._ids is None:
            return self.start <= vocab_id < self.stop
        return bool((self._ids == vocab_id).any())
