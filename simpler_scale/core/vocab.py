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

    ``top`` (a backbone's choice, e.g. the SCALE authors' ``num_logits`` for OpenVLA) keeps only the ``top`` largest
    logits of each row of the slice and masks the rest with ``-inf``: every uncertainty then renormalises over those
    ``top`` tokens (``|V|`` = ``top``) and sampling draws among them; greedy choices are unaffected.
    """

    __slots__ = ("factor", "start", "stop", "top")

    def __init__(self, factor: str, start: int, stop: int, top: int | None = None):
        if not 0 <= start < stop:
            raise ValueError(f"empty or negative id range [{start}, {stop}) for factor {factor!r}")
        if top is not None and not 1 <= top <= stop - start:
            raise ValueError(f"top={top} must lie in [1, {stop - start}] for factor {factor!r}")
        self.factor = factor
        self.start = start
        self.stop = stop
        self.top = None if top == stop - start else top

    def __len__(self) -> int:
        return self.stop - self.start

    def __repr__(self) -> str:
        top = "" if self.top is None else f", top={self.top}"
        return f"VocabSlice({self.factor!r}, [{self.start}, {self.stop}){top})"

    def restrict(self, logits: torch.Tensor) -> torch.Tensor:
        if logits.shape[-1] < self.stop:
            raise ValueError(f"logits have {logits.shape[-1]} entries, {self!r} needs at least {self.stop}")
        restricted = logits[..., self.start : self.stop]
        if self.top is None:
            return restricted
        values, indices = restricted.topk(self.top, -1)
        return torch.full_like(restricted, -torch.inf).scatter(-1, indices, values)

    def to_vocab_id(self, index: torch.Tensor | int) -> torch.Tensor | int:
        return index + self.start

    def contains(self, vocab_id: int) -> bool:
        return self.start <= vocab_id < self.stop
