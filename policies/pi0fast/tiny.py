"""An UNTRAINED tiny π0-FAST that builds from nothing: for tests, benchmarks and dry runs, never for results.

Random weights (seeded) at the "tiny" sizes of ``configuration`` (Gemma width 32 × 2 layers, SigLIP width 32 × 1
layer, 224-px images, the real 257 152-id PaliGemma vocabulary), a FAST tokenizer fitted on synthetic smooth chunks,
a small text tokenizer with PaliGemma's special ids and made-up MEAN_STD statistics of Bridge-like scale. Behaviour
is LeRobot's (prompt format, relaxed decoding), like the parity fixture's tiny model. Its actions mean nothing.

A freshly initialised network argmaxes to arbitrary text ids, so a few deterministic weight edits (of the kind the
parity fixture's recipe makes) steer it to emit FAST tokens whose values depend on the image and the state; that
way end-to-end runs exercise FAST decoding instead of decoding nothing.
"""

from __future__ import annotations

import string

import numpy as np
import torch
from tokenizers import Tokenizer, models, normalizers

from policies.checkpoints import resolve_dtype
from policies.pi0fast.configuration import TEXT_VARIANTS, VISION_VARIANTS, Pi0FastConfig, paligemma_config
from policies.pi0fast.fast_tokenizer import FASTTokenizer
from policies.pi0fast.modeling import Pi0FastModel
from policies.pi0fast.policy import Pi0FastPolicy
from policies.pi0fast.processing import ACTION_KEY, STATE_KEY, Normalizer, TextTokenizer

CHECKPOINT = "tiny"
TINY_WORDS = ("Task", "State", "Action", "pick", "up", "put", "the", "on", "in", "into", "of", "spoon", "towel",
              "carrot", "plate", "stack", "green", "yellow", "red", "block", "cube", "eggplant", "basket")


def tiny_config(**overrides) -> Pi0FastConfig:
    config = Pi0FastConfig(
        paligemma=paligemma_config(TEXT_VARIANTS["tiny"], VISION_VARIANTS["tiny"]), layout="lerobot",
        prompt_format="lerobot", relaxed_decoding=True, chunk_size=5, action_dim=7,
        state_dim=8, tokenizer_max_length=48, max_decoding_steps=12, normalization={"STATE": "MEAN_STD", "ACTION": "MEAN_STD"}, text_tokenizer=CHECKPOINT,
        action_tokenizer=CHECKPOINT,
    )
    return config.with_overrides(**overrides) if overrides else config


def text_pieces() -> list[tuple[str, float]]:
    """Unigram pieces with PaliGemma's special ids (pad 0, eos 1, bos 2, unk 3) that can spell any ASCII text."""
    pieces = [("<pad>", 0.0), ("<eos>", 0.0), ("<bos>", 0.0), ("<unk>", 0.0)]
    pieces += [(c, -10.0) for c in dict.fromkeys(string.printable.replace(" ", "▁"))]
    pieces += [(w, -1.0) for w in TINY_WORDS] + [(f"▁{w}", -1.0) for w in TINY_WORDS]
    return pieces + [(f"▁{n}", -1.0) for n in range(-1, 256)]


def tiny_text_tokenizer(pieces: list[tuple[str, float]] | None = None) -> TextTokenizer:
    """A Unigram tokenizer over ``pieces`` (default ``text_pieces()``)."""
    tokenizer = Tokenizer(models.Unigram(pieces or text_pieces(), unk_id=3, byte_fallback=False))
    tokenizer.normalizer = normalizers.Replace(" ", "▁")
    return TextTokenizer(tokenizer)


def tiny_fast_tokenizer(seed: int = 0) -> FASTTokenizer:
    """FAST fitted on 300 synthetic 5×7 chunks: smooth quadratic motions in [-1, 1] and a ±1 gripper."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, 5)[None, :, None]
    coefficients = rng.uniform(-0.5, 0.5, size=(3, 300, 1, 6))
    motion = coefficients[0] + coefficients[1] * t + coefficients[2] * t**2
    gripper = np.where(rng.random((300, 1, 1)) < 0.5, -1.0, 1.0) * np.ones((1, 5, 1))
    return FASTTokenizer.fit(np.concatenate([motion, gripper], axis=2), vocab_size=1024, scale=10.0)


def tiny_normalizer() -> Normalizer:
    state_mean = torch.tensor([0.3, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.5])
    state_std = torch.tensor([0.05, 0.1, 0.05, 0.2, 0.2, 0.5, 1.0, 0.5])
    action_mean = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.6])
    action_std = torch.tensor([0.01, 0.01, 0.01, 0.03, 0.03, 0.05, 0.5])
    return Normalizer({"STATE": "MEAN_STD", "ACTION": "MEAN_STD"},
                      {STATE_KEY: {"mean": state_mean, "std": state_std},
                       ACTION_KEY: {"mean": action_mean, "std": action_std}})


def tiny_policy(device: str = "cpu", dtype: str | torch.dtype | None = None, seed: int = 0, execute_steps: int = 4,
                **settings) -> Pi0FastPolicy:
    config = tiny_config(**settings)
    fast = tiny_fast_tokenizer(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Pi0FastModel(config)
    stop = config.vocab_size - config.fast_skip_tokens
    _steer_to_fast_tokens(model, range(stop - fast.bpe_vocab_size, stop))
    model.set_dtype(resolve_dtype(dtype, config.dtype))
    model.to(device)
    return Pi0FastPolicy(model, config, tiny_text_tokenizer(), fast, tiny_normalizer(), checkpoint=CHECKPOINT,
                         execute_steps=execute_steps)


@torch.no_grad()
def _steer_to_fast_tokens(model: Pi0FastModel, fast_rows: range) -> None:
    """A shared positive direction (embedding column 0), stronger on the FAST rows of the tied embedding / LM head,
    and a final norm that keeps only that direction's sign, make FAST ids win the argmax; larger layer outputs and
    image features make which FAST id wins depend on the inputs."""
    embedding = model.language_model.embed_tokens.weight
    rows = slice(fast_rows.start, fast_rows.stop)
    embedding[:, 0] += 0.1
    embedding[rows, 0] += 0.1
    embedding[rows, 1:] *= 3.0
    model.language_model.norm.weight[1:] = -2.0
    for layer in model.language_model.layers:
        layer.self_attn.o_proj.weight *= 10.0
        layer.mlp.down_proj.weight *= 10.0
    model.paligemma.model.multi_modal_projector.linear.weight *= 5.0
