"""π0-FAST at full size (PaliGemma-3B: Gemma-2B + SigLIP-so400m) with RANDOM weights: ``load("random-full")``.

For timing and memory at the real architecture without a download; the sizes are
``configs/architectures/pi0fast-paligemma-3b.yaml``. The PaliGemma tokenizer is not available offline, so a
STAND-IN text tokenizer has the real 257 152-id vocabulary and special ids (pad 0, eos 1, bos 2) and spells the
prompt word by word; the FAST tokenizer is fitted on synthetic chunks at the published size (2048 BPE ids, scale
10), so the FAST ids are the real id range; the normaliser is the identity (``lerobot/pi0fast-base`` publishes
no statistics). Random weights never choose a terminator on purpose, so a call runs to ``max_decoding_steps``
(pass a smaller one to time a realistic chunk length). Its actions are noise: use it for timing, never results.
"""

from __future__ import annotations

import numpy as np
import torch

from policies.pi0fast.configuration import TEXT_VARIANTS, VISION_VARIANTS, Pi0FastConfig, paligemma_config
from policies.pi0fast.fast_tokenizer import FASTTokenizer
from policies.pi0fast.modeling import Pi0FastModel
from policies.pi0fast.policy import Pi0FastPolicy
from policies.pi0fast.processing import Normalizer, TextTokenizer
from policies.pi0fast.tiny import text_pieces, tiny_text_tokenizer
from policies.random_weights import META, architecture, materialise, parameters_on_meta

ARCHITECTURE = "pi0fast-paligemma-3b"
CHECKPOINT = "random-full"


def full_config(**overrides) -> Pi0FastConfig:
    facts = architecture(ARCHITECTURE)
    paligemma = paligemma_config(TEXT_VARIANTS[facts["text_variant"]], VISION_VARIANTS[facts["vision_variant"]],
                                 facts["vocab_size"])
    config = Pi0FastConfig(paligemma=paligemma, layout="lerobot", text_tokenizer=CHECKPOINT,
                           action_tokenizer=CHECKPOINT, dtype="bfloat16", **facts["policy"])
    return config.with_overrides(**overrides) if overrides else config


def stand_in_fast_tokenizer(seed: int = 0) -> FASTTokenizer:
    """FAST fitted on 2000 synthetic smooth 10×7 chunks to the published vocabulary size."""
    facts = architecture(ARCHITECTURE)
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, 10)[None, :, None]
    coefficients = rng.uniform(-1.0, 1.0, size=(4, 2000, 1, 7))
    chunks = coefficients[0] + coefficients[1] * t + coefficients[2] * t**2 + coefficients[3] * t**3
    return FASTTokenizer.fit(chunks, vocab_size=facts["fast_vocab_size"], scale=facts["fast_scale"])


def build_full_model(config: Pi0FastConfig, device: torch.device | str, dtype: torch.dtype,
                     seed: int = 0) -> Pi0FastModel:
    """On ``device="meta"`` nothing is allocated; else the parameters are drawn directly in ``dtype`` on ``device``
    (then, as for a loaded checkpoint, the vision tower is kept in float32 under half precision)."""
    device = torch.device(device)
    with torch.device(META if device == META else "cpu"), parameters_on_meta():
        model = Pi0FastModel(config, initialise=False)
    if device != META:
        materialise(model, device, dtype, seed)
        model.set_dtype(dtype)
    return model


def stand_in_text_tokenizer(vocab_size: int) -> TextTokenizer:
    """The tiny word-by-word tokenizer padded with never-chosen ``<unusedN>`` pieces to ``vocab_size`` ids."""
    pieces = text_pieces()
    pieces += [(f"<unused{index}>", -20.0) for index in range(vocab_size - len(pieces))]
    return tiny_text_tokenizer(pieces)


def build_full_policy(device: torch.device | str = "cpu", dtype: torch.dtype = torch.bfloat16, seed: int = 0,
                      execute_steps: int = 4, **settings) -> Pi0FastPolicy:
    config = full_config(**settings)
    return Pi0FastPolicy(build_full_model(config, device, dtype, seed), config,
                         stand_in_text_tokenizer(config.vocab_size), stand_in_fast_tokenizer(seed),
                         Normalizer.identity(), checkpoint=CHECKPOINT, execute_steps=execute_steps)
