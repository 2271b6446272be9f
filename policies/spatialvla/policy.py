"""The SpatialVLA adapter the runner drives: one model call per control step, chunk ensembling, Bridge mapping.

Per control step (SimplerEnv's ``SpatialVLAInference.step`` for widowx_bridge): resize to 224 (area), prompt
``<image>×256 <bos> instruction \\n``, 12 action tokens [translation, rotation, gripper] × 4 chosen by the decoding
method, decoded to a (4, 7) un-normalised chunk, ensembled over the last 4 chunks (temp −0.8), then mapped to the
env's [xyz, axis-angle, ±1 gripper].
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

from policies.bridge_io import to_env_action
from policies.spatialvla.configuration import SpatialVLAConfig, read_config
from policies.spatialvla.modeling import SpatialVLAModel, build_model, load_weights, weight_files
from policies.spatialvla.processing import (
    ACTION_TOKEN,
    DEFAULT_UNNORM_KEY,
    IMAGE_TOKEN,
    SpatialVLAProcessor,
)
from simpler_scale.attention import AttentionTemperature
from simpler_scale.checkpoints import resolve_checkpoint, resolve_dtype
from simpler_scale.ensemble import ActionEnsembler
from simpler_scale.methods import Chooser, DecodingMethod, StepTrace, build_method
from simpler_scale.types import Observation

DEFAULT_CHECKPOINT = "IPEC-COMMUNITY/spatialvla-4b-224-pt"
ENSEMBLE_HORIZON = 4
ENSEMBLE_TEMP = -0.8
PIXEL_DTYPE = torch.bfloat16
"""The dtype the pixel values reach the model in: the original ``predict_action`` casts its inputs to bfloat16."""


class SpatialVLAPolicy:
    name = "spatialvla"

    def __init__(self, model: SpatialVLAModel, processor: SpatialVLAProcessor, checkpoint: str, *,
                 pixel_dtype: torch.dtype = PIXEL_DTYPE):
        check_compatible(model.config, processor)
        if processor.chunk_size < ENSEMBLE_HORIZON:
            raise ValueError(f"the ensembler needs chunks of >= {ENSEMBLE_HORIZON} steps, "
                             f"the checkpoint predicts {processor.chunk_size}")
        self.model = model
        self.processor = processor
        self.checkpoint = checkpoint
        self.pixel_dtype = pixel_dtype
        self.ensembler = ActionEnsembler(horizon=ENSEMBLE_HORIZON, temp=ENSEMBLE_TEMP)
        self.attention = AttentionTemperature(model.vision_attention_modules())
        self.greedy = build_method("greedy")
        self.last_trace: StepTrace | None = None
        self.last_chunk: np.ndarray | None = None  # the latest call's un-normalised (4, 7) chunk, for recorders

    def reset(self) -> None:
        self.ensembler.reset()
        self.greedy.reset()
        self.last_trace = None
        self.last_chunk = None

    def vision_attention_modules(self) -> list[nn.Module]:
        """Every SigLIP self-attention module (ZoeDepth's attention is not part of the vision temperature)."""
        return self.model.vision_attention_modules()

    def token_loop(self, image: np.ndarray, instruction: str) -> Callable[[Chooser], list[int]]:
        """The ``generate(choose)`` of one model call on this observation.

        The image is encoded inside, so a method's vision temperature applies; each of the 12 positions offers the
        full-vocabulary logits (float32, on the CPU where the methods' generators live) with its factor's slice,
        and the chosen id is fed back through the KV cache. Returns the 12 chosen ids.
        """
        pixels = self.processor.pixel_values(image).to(self.pixel_dtype)
        prompt = self.processor.prompt_ids(instruction)
        intrinsic = self.processor.intrinsic
        positions = self.processor.num_action_tokens
        slice_for = self.processor.action_tokenizer.slice_for

        def generate(choose: Chooser) -> list[int]:
            ids = []
            with torch.inference_mode():
                logits, cache = self.model.prefill(prompt, self.model.image_features(pixels, intrinsic))
                for position in range(positions):
                    ids.append(int(choose(position, logits.float().cpu(), slice_for(position))))
                    if position + 1 < positions:
                        logits = self.model.decode_step(ids[-1], cache)
            return ids

        return generate

    def _chunk(self, image: np.ndarray, instruction: str, method: DecodingMethod) -> np.ndarray:
        ids, self.last_trace = method.decode(self.token_loop(image, instruction), self.attention)
        self.last_chunk = self.processor.decode_actions(ids)[1]
        return self.last_chunk

    def predict_chunk(self, image: np.ndarray, instruction: str) -> np.ndarray:
        """The greedy, un-normalised (4, 7) chunk for one image, before ensembling and the env mapping."""
        return self._chunk(image, instruction, self.greedy)

    def act(self, observation: Observation, method: DecodingMethod | None = None) -> np.ndarray:
        chunk = self._chunk(observation.image, observation.instruction, method or self.greedy)
        return to_env_action(self.ensembler.add(chunk))


def check_compatible(config: SpatialVLAConfig, processor: SpatialVLAProcessor) -> None:
    """The tokenizer's and processor's id layout must be the one the model was configured with."""
    tokenizer, actions = processor.tokenizer, processor.action_tokenizer
    problems = []
    if tokenizer.token_to_id(IMAGE_TOKEN) != config.image_token_index:
        problems.append(f"{IMAGE_TOKEN} is id {tokenizer.token_to_id(IMAGE_TOKEN)}, "
                        f"config image_token_index {config.image_token_index}")
    if tokenizer.token_to_id(ACTION_TOKEN.format(0)) != config.action_token_begin_idx:
        problems.append(f"{ACTION_TOKEN.format(0)} is id {tokenizer.token_to_id(ACTION_TOKEN.format(0))}, "
                        f"config action_token_begin_idx {config.action_token_begin_idx}")
    if actions.size != config.spatial_token_num:
        problems.append(f"the action bins give {actions.size} tokens, config spatial_token_num "
                        f"{config.spatial_token_num}")
    if processor.image_seq_length != config.num_image_tokens or processor.image_size != config.vision.image_size:
        problems.append(f"the processor makes {processor.image_seq_length} image tokens at {processor.image_size} px, "
                        f"the vision tower {config.num_image_tokens} at {config.vision.image_size} px")
    if problems:
        raise ValueError("the checkpoint's processor does not fit its model: " + "; ".join(problems))


def load(checkpoint: str | Path = DEFAULT_CHECKPOINT, device: str | torch.device = "cpu",
         dtype: torch.dtype | str | None = None, *, unnorm_key: str = DEFAULT_UNNORM_KEY) -> SpatialVLAPolicy:
    """The SpatialVLA policy from a checkpoint folder, a Hub id (online), ``"tiny"`` (untrained, no files) or
    ``"random-full"`` (the full-size architecture with random weights, for timing; bfloat16 unless ``dtype``)."""
    if str(checkpoint) == "random-full":
        from policies.spatialvla.full import build_full_policy

        return build_full_policy(device=device, dtype=resolve_dtype(dtype, "bfloat16"), unnorm_key=unnorm_key)
    if str(checkpoint) == "tiny":
        from policies.spatialvla.tiny import build_tiny_policy

        return build_tiny_policy(device=device, dtype=resolve_dtype(dtype), unnorm_key=unnorm_key)
    folder = resolve_checkpoint(checkpoint)
    config = read_config(folder)
    weight_files(folder)  # a folder without weights fails here, before anything is built
    processor = SpatialVLAProcessor.from_folder(folder, bos_token_id=config.bos_token_id, unnorm_key=unnorm_key)
    # None → the dtype the checkpoint was saved in (bfloat16 for the official ones, as SIMPLER runs them)
    model = build_model(config, device, resolve_dtype(dtype, config.stored_dtype or "float32"))
    load_weights(model, folder)
    return SpatialVLAPolicy(model, processor, checkpoint=str(checkpoint))
