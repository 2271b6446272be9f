"""Which vocabulary ids one generated position may take.

Autoregressive VLAs share one LM vocabulary between text and action tokens, and some factorise the action vocabulary
(SpatialVLA: translation / rotation / gripper blocks). Uncertainty and sampling must see only the ids that are valid
for the position being decoded, so every policy describes each position with a ``VocabSlice``.
"""

from __future__ import annotations

import torch


class VocabSlice:
    """A contiguous id range ``[start, stop)`` of the vocabulary, named by its ``factor``.

    ``restrict`` maps full-vocabulary logits ``(..., V)`` to slice logits ``(..., |slice|)``; ``to_vocab_id`` maps an
    index into the slice back to the vocabulary id.
    """

    __slots__ = ("factor", "start", "stop")

    def __init__(self, factor: str, start: int, stop: int):
        if not 0 <= start < stop:
            raise ValueError(f"empty or negative id range [{start}, {stop}) for factor {factor!r}")
        self.factor = factor
        self.start = start
        self.stop = stop

    def __len__(self) -> int:
        return self.stop - self.start

    def __repr__(self) -> str:
        return f"VocabSlice({self.factor!r}, [{self.start}, {self.stop}))"

    def restrict(self, logits: torch.Tensor) -> torch.Tensor:
        if logits.shape[-1] < self.stop:
            raise ValueError(f"logits have {logits.shape[-1]} entries, {self!r} needs at least {self.stop}")
        return logits[..., self.start : self.stop]

    def to_vocab_id(self, index: torch.Tensor | int) -> torch.Tensor | int:
        return index + self.start

    def contains(self, vocab_id: int) -> bool:
        return self.start <= vocab_id < self.stop
