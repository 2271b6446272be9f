"""FAST action tokenizer: DCT over time, quantise, byte-level BPE (Pertsch et al., 2025), written for this project.

An action chunk (T, D) becomes a DCT-II (orthonormal) over the time axis of every dimension, rounded after
multiplying by ``scale`` (``np.around``: halves go to even, as the published processor does), flattened
frequency-major (all dimensions of frequency 0, then frequency 1, …), shifted by ``-min_token`` so the smallest
fitted coefficient is symbol 0, written as the characters ``chr(symbol)`` and compressed by a byte-level BPE from the
``tokenizers`` library. Decoding inverts every step.

Compatibility with the published ``physical-intelligence/fast`` processor (``UniversalActionProcessor``): the same
folder layout, the same ids and the same decodes, with two deliberate differences, both counted in ``counts`` and
logged rather than silent:

- **Unrepresentable coefficients are moved, not dropped.** The BPE can only spell the symbols it saw while fitting
  (``alphabet``). The reference turns a coefficient outside that set into a character the BPE silently drops, so the
  sequence decodes to the wrong length and then to zeros. Here such a coefficient moves to the nearest representable
  symbol — outside the fitted range that is clipping into it — and ``counts.clipped`` records it.
  (Below the range the reference clips to symbol 0 itself; that is counted too.)
- **Unknown ids are counted.** Ids outside the BPE vocabulary are dropped by the BPE decoder in both; here they are
  also counted in ``counts.dropped_ids``. (The reference raises on negative ids and returns zeros; here they are
  dropped like any other unknown id.)
- **Invalid byte sequences fail.** Ids whose bytes do not form UTF-8 (possible once symbols need two bytes, i.e. for
  ranges over 128, as in the universal tokenizer) decode in the reference to U+FFFD, read as a coefficient of
  ~65 000 and so an absurd action; here they decode to zeros and count as a failure.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.fft import dct, idct
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers

logger = logging.getLogger(__name__)

PROCESSOR_CONFIG = "processor_config.json"
BPE_FILE = "tokenizer.json"
UNDECODABLE = "\ufffd"
"""What the byte-level decoder writes for bytes that are not valid UTF-8 (symbols ≥ 128 take two bytes)."""
BPE_SUBFOLDER = "bpe_tokenizer"
"""transformers 5.x saves a processor's secondary tokenizer in this subfolder; the 4.x-era hub repo has it on top."""


@dataclass
class FASTCounts:
    """Running tallies of everything the tokenizer had to repair; never reset implicitly."""

    encoded: int = 0  # chunks encoded
    clipped: int = 0  # coefficients moved to the nearest representable symbol
    decoded: int = 0  # id sequences decoded
    dropped_ids: int = 0  # ids outside the BPE vocabulary, ignored
    failures: int = 0  # sequences of the wrong length decoded to zeros (strict mode)
    padded: int = 0  # too-short sequences zero-padded (relaxed mode)
    truncated: int = 0  # too-long sequences cut on the right (relaxed mode)


class FASTTokenizer:
    """Encode (T, D) action chunks to FAST ids and back. Build with ``fit`` or ``from_pretrained``."""

    def __init__(self, bpe: Tokenizer, *, scale: float, min_token: int, vocab_size: int,
                 time_horizon: int | None = None, action_dim: int | None = None):
        self.bpe = bpe
        self.scale = scale
        self.min_token = int(min_token)
        self.vocab_size = int(vocab_size)  # the requested size; the trained BPE may be smaller (``bpe_vocab_size``)
        self.time_horizon = time_horizon
        self.action_dim = action_dim
        self.alphabet = self._representable_symbols()
        if self.alphabet.size == 0:
            raise ValueError("the BPE tokenizer cannot represent any FAST symbol; is it a FAST tokenizer?")
        self.counts = FASTCounts()

    # ----------------------------------------------------------------------------------------------- building
    @classmethod
    def fit(cls, chunks: np.ndarray | Sequence[np.ndarray], vocab_size: int = 2048, scale: float = 10.0
            ) -> FASTTokenizer:
        """Fits the quantiser range and the BPE on action chunks (N, T, D), as the published processor does."""
        if len(chunks) == 0:
            raise ValueError("fit needs at least one action chunk")
        flat = [_quantize(_as_chunk(chunk), scale).ravel() for chunk in chunks]
        every = np.concatenate(flat)
        min_token, max_token = int(every.min()), int(every.max())
        if max_token - min_token > vocab_size:
            raise ValueError(f"vocab_size {vocab_size} is smaller than the quantised range {max_token - min_token} "
                             f"([{min_token}, {max_token}]); raise vocab_size or lower scale")
        bpe = Tokenizer(models.BPE())
        bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
        bpe.decoder = decoders.ByteLevel()
        bpe.post_processor = processors.ByteLevel(trim_offsets=False)
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size, min_frequency=2, show_progress=False, special_tokens=[],
            initial_alphabet=[chr(i) for i in range(max_token - min_token + 1)], max_token_length=10000,
        )
        bpe.train_from_iterator((_to_text(q - min_token) for q in flat), trainer=trainer)
        return cls(bpe, scale=scale, min_token=min_token, vocab_size=vocab_size)

    @classmethod
    def from_pretrained(cls, folder: str | Path) -> FASTTokenizer:
        """Loads a saved FAST processor: ``processor_config.json`` plus the BPE ``tokenizer.json``, either in the
        ``bpe_tokenizer/`` subfolder (transformers 5.x) or beside the config (the published hub repo)."""
        folder = Path(folder)
        config_path = folder / PROCESSOR_CONFIG
        if not config_path.is_file():
            raise FileNotFoundError(f"no FAST tokenizer in {folder}: {PROCESSOR_CONFIG} is missing")
        candidates = [folder / BPE_SUBFOLDER / BPE_FILE, folder / BPE_FILE]
        bpe_path = next((p for p in candidates if p.is_file()), None)
        if bpe_path is None:
            raise FileNotFoundError(f"no BPE tokenizer for the FAST tokenizer in {folder}: looked for "
                                    f"{', '.join(str(p) for p in candidates)}")
        config = json.loads(config_path.read_text())
        missing = [key for key in ("scale", "min_token") if key not in config]
        if missing:
            raise ValueError(f"{config_path} lacks {', '.join(missing)}")
        return cls(Tokenizer.from_file(str(bpe_path)), scale=config["scale"], min_token=config["min_token"],
                   vocab_size=config.get("vocab_size", 0), time_horizon=config.get("time_horizon"),
                   action_dim=config.get("action_dim"))

    def save_pretrained(self, folder: str | Path) -> None:
        """Writes the transformers 5.x layout, which the published processor reloads."""
        folder = Path(folder)
        (folder / BPE_SUBFOLDER).mkdir(parents=True, exist_ok=True)
        config = {"action_dim": self.action_dim, "min_token": self.min_token,
                  "processor_class": "UniversalActionProcessor", "scale": self.scale,
                  "time_horizon": self.time_horizon, "vocab_size": self.vocab_size}
        (folder / PROCESSOR_CONFIG).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
        self.bpe.save(str(folder / BPE_SUBFOLDER / BPE_FILE))
        tokenizer_config = {"backend": "tokenizers", "clean_up_tokenization_spaces": False,
                            "processor_class": "UniversalActionProcessor", "tokenizer_class": "TokenizersBackend"}
        (folder / BPE_SUBFOLDER / "tokenizer_config.json").write_text(json.dumps(tokenizer_config, indent=2) + "\n")

    # ----------------------------------------------------------------------------------------------- encoding
    @property
    def bpe_vocab_size(self) -> int:
        """How many FAST ids exist (the trained BPE can stop short of ``vocab_size``)."""
        return self.bpe.get_vocab_size()

    def quantize(self, chunk: np.ndarray) -> np.ndarray:
        """round(DCT-II-ortho over time × scale) as integers (T, D)."""
        return _quantize(_as_chunk(chunk), self.scale)

    def symbols(self, chunk: np.ndarray) -> np.ndarray:
        """The flattened pre-BPE symbols, each moved into ``alphabet`` (moves are counted in ``counts.clipped``)."""
        raw = self.quantize(chunk).ravel() - self.min_token
        nearest = _nearest(self.alphabet, raw)
        moved = int(np.count_nonzero(nearest != raw))
        if moved:
            self.counts.clipped += moved
            logger.warning("FAST: %d of %d coefficients were outside what the tokenizer can represent and were "
                           "moved to the nearest representable value (symbols %s)", moved, raw.size,
                           sorted(set(raw[nearest != raw].tolist())))
        return nearest

    def encode(self, chunk: np.ndarray) -> list[int]:
        """FAST ids of one (T, D) chunk."""
        ids = self.bpe.encode(_to_text(self.symbols(chunk))).ids
        self.counts.encoded += 1
        return ids

    def decode(self, ids: Sequence[int], time_horizon: int | None = None, action_dim: int | None = None, *,
               relaxed: bool = False) -> np.ndarray:
        """The (T, D) chunk of FAST ids.

        Strict (default, the published processor): a sequence that does not spell exactly T·D coefficients decodes to
        zeros (counted in ``counts.failures`` and logged). ``relaxed`` (LeRobot's policy): zero-pad or right-truncate
        to T·D coefficients instead (counted in ``counts.padded`` / ``counts.truncated``).
        """
        time_horizon, action_dim = self._chunk_shape(time_horizon, action_dim)
        chunk = self.try_decode(ids, time_horizon, action_dim, relaxed=relaxed)
        return np.zeros((time_horizon, action_dim)) if chunk is None else chunk

    def try_decode(self, ids: Sequence[int], time_horizon: int | None = None, action_dim: int | None = None, *,
                   relaxed: bool = False) -> np.ndarray | None:
        """``decode``, with None where it would return its failure's zeros (counted and logged all the same)."""
        time_horizon, action_dim = self._chunk_shape(time_horizon, action_dim)
        ids = [int(i) for i in ids]
        known = [i for i in ids if 0 <= i < self.bpe_vocab_size]
        self.counts.decoded += 1
        if len(known) != len(ids):
            self.counts.dropped_ids += len(ids) - len(known)
            logger.warning("FAST: ignored %d ids outside the vocabulary [0, %d): %s", len(ids) - len(known),
                           self.bpe_vocab_size, [i for i in ids if not 0 <= i < self.bpe_vocab_size])
        text = self.bpe.decode(known)
        expected = time_horizon * action_dim
        if UNDECODABLE in text:
            self.counts.failures += 1
            logger.warning("FAST: ids %s do not form valid UTF-8 (their bytes split a character); returning zeros", ids)
            return None
        coefficients = np.array([ord(c) for c in text], dtype=np.int64) + self.min_token
        if coefficients.size != expected:
            if not relaxed:
                self.counts.failures += 1
                logger.warning("FAST: ids %s decode to %d coefficients, not %d×%d; returning zeros", ids,
                               coefficients.size, time_horizon, action_dim)
                return None
            if coefficients.size < expected:
                self.counts.padded += 1
                coefficients = np.pad(coefficients, (0, expected - coefficients.size))
            else:
                self.counts.truncated += 1
                coefficients = coefficients[:expected]
        return idct(coefficients.reshape(time_horizon, action_dim) / self.scale, axis=0, norm="ortho")

    # ----------------------------------------------------------------------------------------------- internals
    def _chunk_shape(self, time_horizon: int | None, action_dim: int | None) -> tuple[int, int]:
        time_horizon = time_horizon or self.time_horizon
        action_dim = action_dim or self.action_dim
        if not time_horizon or not action_dim:
            raise ValueError("decode needs time_horizon and action_dim (this tokenizer's config does not fix them)")
        return time_horizon, action_dim

    def _representable_symbols(self) -> np.ndarray:
        """Symbols s whose character survives a BPE round trip; any string of them then does too."""
        candidates = [chr(s) for s in range(max(self.vocab_size, self.bpe_vocab_size) + 1)]
        encodings = self.bpe.encode_batch(candidates)
        decoded = self.bpe.decode_batch([e.ids for e in encodings])
        return np.array([s for s, text in enumerate(decoded) if text == candidates[s]], dtype=np.int64)


def _as_chunk(chunk: np.ndarray) -> np.ndarray:
    chunk = np.asarray(chunk, dtype=np.float64)
    if chunk.ndim != 2 or 0 in chunk.shape:
        raise ValueError(f"an action chunk is a non-empty (T, D) array, got shape {chunk.shape}")
    if not np.isfinite(chunk).all():
        raise ValueError("an action chunk must be finite (it contains NaN or inf)")
    return chunk


def _quantize(chunk: np.ndarray, scale: float) -> np.ndarray:
    return np.around(dct(chunk, axis=0, norm="ortho") * scale).astype(np.int64)


def _to_text(symbols: np.ndarray) -> str:
    return "".join(map(chr, symbols.tolist()))


def _nearest(sorted_values: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """The nearest of ``sorted_values`` to each query (ties go to the smaller value)."""
    right = np.searchsorted(sorted_values, queries).clip(0, len(sorted_values) - 1)
    left = (right - 1).clip(0)
    take_right = np.abs(sorted_values[right] - queries) < np.abs(queries - sorted_values[left])
    return sorted_values[np.where(take_right, right, left)]
