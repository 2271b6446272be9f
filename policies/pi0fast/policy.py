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
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from policies.bridge_io import to_env_action
from policies.pi0fast.configuration import Pi0FastConfig
from policies.pi0fast.fast_tokenizer import FASTTokenizer
from policies.pi0fast.modeling import Pi0FastModel
from policies.pi0fast.processing import (
    ACTION_KEY,
    STATE_KEY,
    Normalizer,
    TextTokenizer,
    discretize_state,
    image_pixels,
    prompt_text,
)
from simpler_scale.core.attention import AttentionTemperature
from simpler_scale.core.decoding import greedy
from simpler_scale.core.methods import BatchChooser, Chooser, DecodingMethod, Greedy, MethodBatch, one_episode
from simpler_scale.core.traces import StepTrace
from simpler_scale.core.types import Observation
from simpler_scale.core.vocab import VocabSlice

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
        self.fast_slice = VocabSlice("fast", start, stop)
        self.attention = AttentionTemperature(model.vision_attention_modules())
        self.missing_prefix = 0  # generations without the "Action:" part their format requires (decoded to zeros)
        self.reset()

    # ------------------------------------------------------------------------------------------- the Policy API
    @property
    def decode_failures(self) -> int:
        """Model calls whose tokens did not decode to a chunk (zeros were executed instead), since loading."""
        return self.fast.counts.failures + self.missing_prefix

    def reset(self, episodes: int = 1) -> None:
        """Starts ``episodes`` episodes played side by side, each with its own action queue."""
        self._queues: list[deque[np.ndarray]] = [deque() for _ in range(episodes)]
        self.greedy = [Greedy() for _ in range(episodes)]
        self.last_traces: list[StepTrace | None] = [None] * episodes
        self.episode_decode_failures = [0] * episodes  # per episode, since reset: see ``decode_failures``
        self.last_generated_batch: list[list[int]] = []  # PaliGemma ids of the latest model call, per sample

    @property
    def last_trace(self) -> StepTrace | None:
        """The first episode's latest decision (the whole story when one episode is played)."""
        return self.last_traces[0]

    @property
    def last_generated(self) -> list[int] | None:
        """The first sample's PaliGemma ids of the latest model call."""
        return self.last_generated_batch[0] if self.last_generated_batch else None

    def vision_attention_modules(self) -> list[nn.Module]:
        return self.model.vision_attention_modules()

    def act_batch(self, observations: Sequence[Observation], methods: Sequence[DecodingMethod] | None = None
                  ) -> np.ndarray:
        """The (B, 7) env actions of the B episodes started by ``reset(B)``; the model runs, in one batched call,
        for the episodes whose executed part of the last chunk is used up."""
        if len(observations) != len(self._queues):
            raise ValueError(f"{len(observations)} observations for {len(self._queues)} episodes; call "
                             f"reset({len(observations)}) first")
        methods = list(methods or self.greedy)
        calling = [b for b, queue in enumerate(self._queues) if not queue]
        self.last_traces = [None] * len(observations)
        if calling:
            chunks, traces, failures = self._predict([observations[b].image for b in calling],
                                                     [observations[b].instruction for b in calling],
                                                     [observations[b].state for b in calling],
                                                     [methods[b] for b in calling])
            for b, chunk, trace, failed in zip(calling, chunks, traces, failures, strict=True):
                self._queues[b].extend(chunk[: self.execute_steps])
                self.last_traces[b] = trace
                self.episode_decode_failures[b] += failed
        return np.stack([to_env_action(queue.popleft()) for queue in self._queues])

    def act(self, observation: Observation, method: DecodingMethod | None = None) -> np.ndarray:
        """The 7-D env action of the one episode started by ``reset()``."""
        return self.act_batch([observation], None if method is None else [method])[0]

    def predict_chunks(self, images: Sequence[np.ndarray], instructions: Sequence[str],
                       states: Sequence[np.ndarray], methods: Sequence[DecodingMethod] | None = None) -> np.ndarray:
        """The un-normalised (B, chunk_size, action_dim) chunks of one batched call, before axis-angle / gripper
        mapping; greedy unless methods are given. Sets ``last_traces``."""
        methods = methods or [Greedy() for _ in images]
        chunks, self.last_traces, _ = self._predict(images, instructions, states, methods)
        return chunks

    def predict_chunk(self, image: np.ndarray, instruction: str, state: np.ndarray,
                      method: DecodingMethod | None = None) -> np.ndarray:
        """``predict_chunks`` for one frame: the (chunk_size, action_dim) chunk. Sets ``last_trace``."""
        return self.predict_chunks([image], [instruction], [state], None if method is None else [method])[0]

    def _predict(self, images, instructions, states, methods) -> tuple[np.ndarray, list[StepTrace], list[bool]]:
        """Chunks, traces and whether each sample's generation failed to decode (zeros were returned)."""
        inputs = [self.prepare(*observation) for observation in zip(images, instructions, states, strict=True)]
        generated, traces = MethodBatch(methods).decode(self.batch_generator(inputs), self.attention)
        self.last_generated_batch = generated
        chunks, failures = [], []
        for ids in generated:
            before = self.decode_failures
            chunks.append(self.unnormalize(self.decode_actions(ids)))
            failures.append(self.decode_failures > before)
        return np.stack(chunks), traces, failures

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

    def _prefix_ids(self, inputs: PreparedInputs) -> list[int]:
        prefix_ids = [i for i, valid in zip(inputs.prompt_ids, inputs.prompt_mask, strict=True) if valid]
        if self.config.prompt_format == "lerobot":
            prefix_ids.append(self.text.bos_id)  # LeRobot generates from a BOS placed after the (dropped) padding
        return prefix_ids

    def batch_generator(self, inputs: Sequence[PreparedInputs]) -> Callable[[BatchChooser], list[list[int]]]:
        """``generate(choose)`` for one batched model call: returns each sample's generated PaliGemma ids.

        Every sample runs its own format logic (structural prefix, FAST positions) and stops at its own terminator;
        samples that stopped leave ``choose`` (their rows still ride along in the batch, fed their terminator).
        """
        prefixes = [self._prefix_ids(i) for i in inputs]
        terminators = {self.text.end_id, self.text.eos_id}
        action_prefix = self.text.action_prefix_ids
        batch = len(inputs)

        def generate(choose: BatchChooser) -> list[list[int]]:
            model = self.model
            images = model.embed_image(torch.cat([i.pixels for i in inputs]))
            text = [model.embed_text(torch.tensor([ids], device=self.device))[0] for ids in prefixes]
            logits, state = model.prefill([torch.cat([image, t.to(image.dtype)]) for image, t in zip(images, text,
                                                                                                       strict=True)])
            generated: list[list[int]] = [[] for _ in range(batch)]
            fast_positions = [0] * batch
            running = list(range(batch))
            for step in range(self.config.max_decoding_steps):
                rows = logits if len(running) == batch else logits[running]
                tops = greedy(rows).tolist()
                vocabs = []
                for b, top in zip(running, tops, strict=True):
                    done = generated[b]
                    in_prefix = fast_positions[b] == 0 and len(done) < len(action_prefix) \
                        and done == action_prefix[: len(done)] and top == action_prefix[len(done)]
                    vocabs.append(None if in_prefix or top in terminators else self.fast_slice)
                positions = [fast_positions[b] for b in running]
                tokens = choose(positions, rows, vocabs, running, greedy_ids=tops)
                for b, token, vocab in zip(running, tokens, vocabs, strict=True):
                    generated[b].append(token)
                    fast_positions[b] += vocab is not None
                running = [b for b in running if generated[b][-1] not in terminators]
                if not running or step == self.config.max_decoding_steps - 1:
                    break
                logits = model.extend([g[-1] for g in generated], state)
            return generated

        return generate

    def generator(self, inputs: PreparedInputs) -> Callable[[Chooser], list[int]]:
        """``batch_generator`` for one sample, asking ``choose(position, logits (V,), vocab)``."""
        generate = self.batch_generator([inputs])
        return lambda choose: generate(one_episode(choose))[0]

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
