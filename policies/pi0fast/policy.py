"""The π0-FAST policy adapter: Bridge observations in, 7-D WidowX actions out, decoding through the core's methods.

Per model call: resize the frame to 224, normalise and discretise the 8-D Bridge state into the prompt, then
``generate(choose)`` encodes the image (inside, so the method's vision temperature applies), prefills the
bidirectional prefix and decodes token by token on the KV cache. Each position is either *structural* — the
``"Action: "`` prefix tokens while they are the model's top choice before the first action token, and the ``"|"`` /
EOS terminators — which ``choose`` takes greedily and untraced (``vocab=None``), or a *FAST position*, whose slice
is every FAST id (contiguous PaliGemma ids ``vocab − 1 − skip − fast``); FAST positions are counted from 0, so
SCALE's ``sampled_positions=5`` samples the five lowest-frequency tokens. Generation stops at a terminator or after
``max_decoding_steps``.

The decoded chunk (``chunk_size`` steps) is un-normalised with the checkpoint's statistics; the first
``execute_steps`` (4) are executed open-loop before the model is asked again, as the community SIMPLER wrappers do,
and each goes through ``policies.bridge_io.to_env_action``.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from policies.bridge_io import to_env_action
from policies.pi0fast.configuration import Pi0FastConfig, read_config
from policies.pi0fast.fast_tokenizer import FASTTokenizer
from policies.pi0fast.modeling import Pi0FastModel, checkpoint_tensors, load_weights
from policies.pi0fast.processing import (
    ACTION_KEY,
    STATE_KEY,
    Normalizer,
    TextTokenizer,
    discretize_state,
    image_pixels,
    prompt_text,
)
from simpler_scale.attention import AttentionTemperature
from simpler_scale.checkpoints import resolve_checkpoint, resolve_dtype
from simpler_scale.methods import Chooser, DecodingMethod, Greedy, StepTrace
from simpler_scale.types import Observation
from simpler_scale.vocab import VocabSlice

logger = logging.getLogger(__name__)

DEFAULT_CHECKPOINT = None
"""No Bridge-fine-tuned π0-FAST in LeRobot's PyTorch layout is published that we could find (the public Bridge π0
checkpoints are flow-matching π0 or openpi/JAX); ``lerobot/pi0fast-base`` loads but is not Bridge-tuned. So there
is no default: pass a local folder, a hub id, or "tiny"."""

@dataclass
class PreparedInputs:
    """One model call's inputs, after processing (kept for inspection and parity checks)."""

    pixels: torch.Tensor  # (1, 3, S, S) in [-1, 1]
    state_normalized: np.ndarray
    prompt: str
    prompt_ids: list[int]  # padded to tokenizer_max_length
    prompt_mask: list[bool]


class Pi0FastPolicy:
    name = "pi0fast"

    def __init__(self, model: Pi0FastModel, config: Pi0FastConfig, text_tokenizer: TextTokenizer,
                 fast_tokenizer: FASTTokenizer, normalizer: Normalizer, *, checkpoint: str, execute_steps: int = 4):
        if not 1 <= execute_steps <= config.chunk_size:
            raise ValueError(f"execute_steps must lie in [1, chunk_size={config.chunk_size}], got {execute_steps}")
        self.model, self.config = model, config
        self.text, self.fast, self.normalizer = text_tokenizer, fast_tokenizer, normalizer
        self.checkpoint = checkpoint
        self.execute_steps = execute_steps
        self.device = model.paligemma.lm_head.weight.device
        stop = config.vocab_size - config.fast_skip_tokens
        start = stop - fast_tokenizer.bpe_vocab_size
        structural = (text_tokenizer.bos_id, text_tokenizer.eos_id, text_tokenizer.end_id,
                      *text_tokenizer.action_prefix_ids)
        if start <= max(structural):
            raise ValueError(f"the FAST ids (PaliGemma ids [{start}, {stop})) overlap the text tokens the policy relies "
                             f"on; vocab_size {config.vocab_size} is too small for {fast_tokenizer.bpe_vocab_size} "
                             f"FAST ids")
        self.fast_slice = VocabSlice.from_range("fast", start, stop)
        self.attention = AttentionTemperature(model.vision_attention_modules())
        self.greedy = Greedy()
        self.missing_prefix = 0  # generations without the "Action:" part their format requires (decoded to zeros)
        self.last_trace: StepTrace | None = None
        self.last_generated: list[int] | None = None  # PaliGemma ids of the latest model call
        self._queue: deque[np.ndarray] = deque()

    # ------------------------------------------------------------------------------------------- the Policy API
    @property
    def decode_failures(self) -> int:
        """Model calls whose tokens did not decode to a chunk (zeros were executed instead), since loading."""
        return self.fast.counts.failures + self.missing_prefix

    def reset(self) -> None:
        self._queue.clear()
        self.greedy.reset()
        self.last_trace = None

    def vision_attention_modules(self) -> list[nn.Module]:
        return self.model.vision_attention_modules()

    def act(self, observation: Observation, method: DecodingMethod | None = None) -> np.ndarray:
        """The 7-D env action; the model runs only when the executed part of the last chunk is used up."""
        if self._queue:
            self.last_trace = None
        else:
            chunk = self.predict_chunk(observation.image, observation.instruction, observation.state, method)
            self._queue.extend(chunk[: self.execute_steps])
        return to_env_action(self._queue.popleft())

    def predict_chunk(self, image: np.ndarray, instruction: str, state: np.ndarray,
                      method: DecodingMethod | None = None) -> np.ndarray:
        """The un-normalised (chunk_size, action_dim) chunk for one frame, before axis-angle / gripper mapping;
        greedy unless a method is given. Sets ``last_trace``."""
        inputs = self.prepare(image, instruction, state)
        generated, self.last_trace = (method or self.greedy).decode(self.generator(inputs), self.attention)
        self.last_generated = generated
        return self.unnormalize(self.decode_actions(generated))

    # ------------------------------------------------------------------------------------------- the pieces
    def prepare(self, image: np.ndarray, instruction: str, state: np.ndarray) -> PreparedInputs:
        state = np.asarray(state)
        if state.shape != (self.config.state_dim,) or not np.issubdtype(state.dtype, np.number):
            raise ValueError(f"the state must be a numeric ({self.config.state_dim},) vector, got {state.dtype} "
                             f"{state.shape}")
        if not np.isfinite(state).all():
            raise ValueError(f"the state must be finite, got {state}")
        normalized = self.normalizer.normalize(STATE_KEY, torch.from_numpy(state.astype(np.float32))).numpy()
        prompt = prompt_text(instruction, discretize_state(normalized), self.config.prompt_format)
        ids, mask = self.text.prompt_ids(prompt, self.config.tokenizer_max_length)
        pixels = image_pixels(image, self.config.image_size).to(self.device)
        return PreparedInputs(pixels, normalized, prompt, ids, mask)

    def generator(self, inputs: PreparedInputs) -> Callable[[Chooser], list[int]]:
        """``generate(choose)`` for one model call: returns the generated PaliGemma ids."""
        prefix_ids = [i for i, valid in zip(inputs.prompt_ids, inputs.prompt_mask, strict=True) if valid]
        if self.config.prompt_format == "lerobot":
            prefix_ids.append(self.text.bos_id)  # LeRobot generates from a BOS placed after the (dropped) padding
        terminators = {self.text.end_id, self.text.eos_id}
        action_prefix = self.text.action_prefix_ids

        def generate(choose: Chooser) -> list[int]:
            model = self.model
            image = model.embed_image(inputs.pixels)
            text = model.embed_text(torch.tensor([prefix_ids], device=self.device))
            logits, cache = model.prefill(torch.cat([image, text.to(image.dtype)], dim=1))
            generated: list[int] = []
            fast_positions = 0
            for step in range(self.config.max_decoding_steps):
                top = int(logits.argmax())
                in_prefix = fast_positions == 0 and len(generated) < len(action_prefix) \
                    and generated == action_prefix[: len(generated)] and top == action_prefix[len(generated)]
                if in_prefix or top in terminators:
                    token = choose(fast_positions, logits, None)
                else:
                    token = choose(fast_positions, logits, self.fast_slice)
                    fast_positions += 1
                generated.append(token)
                if token in terminators or step == self.config.max_decoding_steps - 1:
                    break
                logits = model.extend(token, cache)
            return generated

        return generate

    def fast_ids(self, generated: list[int]) -> list[int] | None:
        """The FAST ids of a generation, extracted as the configured format does; None when it has no action part."""
        ids = list(generated)
        prefix = self.text.action_prefix_ids
        if self.config.prompt_format == "openpi":  # text after the first "Action: ", up to the first "|"
            start = _find(ids, prefix)
            if start is None:
                return None
            ids = ids[start + len(prefix):]
            ids = ids[: ids.index(self.text.end_id)] if self.text.end_id in ids else ids
        else:  # LeRobot: cut at the first "|", then remove every "Action: " run
            if self.config.validate_action_prefix and ids[:2] != prefix[:2]:
                return None
            ids = ids[: ids.index(self.text.end_id)] if self.text.end_id in ids else ids
            ids = _remove_runs(ids, prefix)
        return [self.config.vocab_size - 1 - self.config.fast_skip_tokens - i for i in ids]

    def decode_actions(self, generated: list[int]) -> np.ndarray:
        """The normalised (chunk_size, action_dim) chunk of a generation, in float32 as LeRobot returns it."""
        fast_ids = self.fast_ids(generated)
        shape = (self.config.chunk_size, self.config.action_dim)
        if fast_ids is None:
            self.missing_prefix += 1
            logger.warning("π0-FAST: the generation %s has no 'Action:' part; returning a zero chunk", generated)
            return np.zeros(shape, dtype=np.float32)
        return self.fast.decode(fast_ids, *shape, relaxed=self.config.relaxed_decoding).astype(np.float32)

    def unnormalize(self, normalized: np.ndarray) -> np.ndarray:
        return self.normalizer.unnormalize(ACTION_KEY, torch.from_numpy(normalized)).numpy()


def load(checkpoint: str | None = DEFAULT_CHECKPOINT, device: str = "cpu", dtype: str | torch.dtype | None = None,
         *, execute_steps: int = 4, **settings) -> Pi0FastPolicy:
    """A π0-FAST policy from a checkpoint folder, a hub id, "tiny" (untrained, built without files) or
    "random-full" (PaliGemma-3B sizes, random weights; bfloat16 unless ``dtype``).

    ``settings`` override ``Pi0FastConfig`` fields (e.g. ``prompt_format="openpi"``); ``dtype`` None keeps the
    checkpoint's.
    """
    if checkpoint is None:
        raise ValueError("π0-FAST has no default checkpoint (no Bridge-tuned one is published in LeRobot's layout); "
                         "pass a local folder, a hub id, or 'tiny' for the untrained tiny model")
    if checkpoint == "random-full":  # the full-size architecture with random weights, for timing
        from policies.pi0fast.full import build_full_policy

        return build_full_policy(device=device, dtype=resolve_dtype(dtype, "bfloat16"), execute_steps=execute_steps,
                                 **settings)
    if checkpoint == "tiny":
        from policies.pi0fast.tiny import tiny_policy

        return tiny_policy(device=device, dtype=dtype, execute_steps=execute_steps, **settings)
    folder = resolve_checkpoint(checkpoint)
    tensors = checkpoint_tensors(folder)
    config = read_config(folder, {key: shape for key, (_, _, shape) in tensors.items()})
    config = config.with_overrides(**settings) if settings else config
    torch_dtype = resolve_dtype(dtype, config.dtype)
    target = torch.device(device)
    model = Pi0FastModel(config, initialise=False)
    load_weights(model, tensors, config.layout, target, torch_dtype)
    model.set_dtype(torch_dtype)
    model.to(target)
    normalizer = Normalizer.from_lerobot(folder)
    if normalizer is None:
        if any(mode != "IDENTITY" for mode in config.normalization.values()):
            raise FileNotFoundError(f"{folder} asks for {config.normalization} normalisation but has no LeRobot "
                                    f"policy_preprocessor.json / policy_postprocessor.json with the statistics")
        logger.warning("π0-FAST: %s has no normalisation statistics; states and actions are used as they are", folder)
        normalizer = Normalizer.identity()
    return Pi0FastPolicy(model, config, TextTokenizer.from_folder(_companion(folder, config.text_tokenizer)),
                         FASTTokenizer.from_pretrained(_companion(folder, config.action_tokenizer)), normalizer,
                         checkpoint=str(checkpoint), execute_steps=execute_steps)


def _companion(folder: Path, name: str) -> Path:
    """A tokenizer named in the config: a folder inside the checkpoint (or any local path), else a hub id."""
    for candidate in (folder / name, Path(name).expanduser()):
        if candidate.is_dir():
            return candidate
    return resolve_checkpoint(name)


def _find(ids: list[int], pattern: list[int]) -> int | None:
    return next((i for i in range(len(ids) - len(pattern) + 1) if ids[i : i + len(pattern)] == pattern), None)


def _remove_runs(ids: list[int], pattern: list[int]) -> list[int]:
    kept, i = [], 0
    while i < len(ids):
        if ids[i : i + len(pattern)] == pattern:
            i += len(pattern)
        else:
            kept.append(ids[i])
            i += 1
    return kept
