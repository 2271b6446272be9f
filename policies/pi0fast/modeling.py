"""The π0-FAST network: transformers' ``PaliGemmaForConditionalGeneration`` driven the way π0-FAST uses it.

π0-FAST does not use PaliGemma's ``forward``/``generate``: its prefix (image tokens + prompt) is attended
bidirectionally and generation then runs token by token on a KV cache. So the port calls the parts itself — SigLIP,
the projector, the Gemma decoder layers with ``is_causal=False`` and no mask (a single new token may see everything
before it, and the prefix sees all of itself), the final norm and the LM head.

Weights load from safetensors only, through an explicit key map per layout; any missing or unexpected key and any
shape mismatch is an error that names them. The LM head and the token embeddings are one tied tensor, as in
PaliGemma: LeRobot's loader copies ``lm_head`` over ``embed_tokens``, so in that layout ``lm_head`` is the one
used; plain PaliGemma checkpoints often store only ``embed_tokens``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import torch
from safetensors import safe_open
from torch import nn
from transformers import DynamicCache, PaliGemmaForConditionalGeneration
from transformers.initialization import no_init_weights

from policies.batching import Generation, LeftPadding
from policies.checkpoints import CheckpointError, check_safetensors, weight_files
from policies.pi0fast.configuration import LEROBOT_WEIGHT_PREFIXES, Pi0FastConfig

logger = logging.getLogger(__name__)

EMBED_KEY = "model.language_model.embed_tokens.weight"
HEAD_KEY = "lm_head.weight"
KEY_MAPS = {
    "lerobot": tuple((prefix, "") for prefix in LEROBOT_WEIGHT_PREFIXES),
    "paligemma": (  # transformers 4.x names first, then the 5.x names, which are the module's own
        ("language_model.model.", "model.language_model."),
        ("language_model.lm_head.", "lm_head."),
        ("vision_tower.", "model.vision_tower."),
        ("multi_modal_projector.", "model.multi_modal_projector."),
        ("model.", "model."),
        ("lm_head.", "lm_head."),
    ),
}
"""Checkpoint key prefix → module key prefix, tried in order; a key no rule matches is unexpected."""
FLOAT32_PARAMETERS = ("vision_tower", "multi_modal_projector", "input_layernorm", "post_attention_layernorm",
                      "model.norm")
"""Parameter-name parts LeRobot 0.6 keeps in float32 under ``"dtype": "bfloat16"`` (substring match, as it does)."""


class WeightLoadError(CheckpointError):
    """The checkpoint's tensors do not fit the model."""


class Pi0FastModel(nn.Module):
    """PaliGemma parts plus the three calls π0-FAST decoding needs: ``embed_image``, ``prefill``, ``extend``."""

    def __init__(self, config: Pi0FastConfig, *, initialise: bool = True):
        super().__init__()
        if initialise:
            self.paligemma = PaliGemmaForConditionalGeneration(config.paligemma)
        else:  # the weights come from a checkpoint: skip the (slow, large) random initialisation
            with no_init_weights():
                self.paligemma = PaliGemmaForConditionalGeneration(config.paligemma)
        self.paligemma.lm_head.weight = self.language_model.embed_tokens.weight
        self.decode_position_gap = config.decode_position_gap  # openpi decodes step k at prefix length + 1 + k
        self.eval()

    @property
    def language_model(self) -> nn.Module:
        return self.paligemma.model.language_model

    @property
    def vision_tower(self) -> nn.Module:
        return self.paligemma.model.vision_tower

    def vision_attention_modules(self) -> list[nn.Module]:
        return [layer.self_attn for layer in self.vision_tower.vision_model.encoder.layers]

    def set_dtype(self, dtype: torch.dtype) -> None:
        """Casts the model; in half precision the parameters LeRobot 0.6's ``to_bfloat16_for_selected_params`` keeps
        in float32 stay float32 (the vision tower, the projector and the RMSNorm weights)."""
        self.to(dtype)
        if dtype != torch.float32:
            for name, parameter in self.paligemma.named_parameters():
                if any(selector in name for selector in FLOAT32_PARAMETERS):
                    parameter.data = parameter.data.float()

    @torch.no_grad()
    def embed_image(self, pixels: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) pixels in [-1, 1] → (B, image tokens, width) projected features."""
        features = self.vision_tower(pixel_values=pixels.float()).last_hidden_state
        projector = self.paligemma.model.multi_modal_projector
        return projector(features.to(projector.linear.weight.dtype)).to(self.language_model.embed_tokens.weight.dtype)

    @torch.no_grad()
    def embed_text(self, ids: torch.Tensor) -> torch.Tensor:
        """Token embeddings × √width (transformers' Gemma embedding scales them itself)."""
        return self.language_model.embed_tokens(ids)

    @torch.no_grad()
    def prefill(self, prefixes: Sequence[torch.Tensor]) -> tuple[torch.Tensor, Generation]:
        """Runs B bidirectional prefixes (each (L_b, width) or (1, L_b, width)), left-padded to one length
        (``policies.batching``); returns the logits (B, V) that choose each sample's first token and the state.

        The generated tokens then take positions from prefix length + the config's ``decode_position_gap`` on."""
        prefixes = [p.reshape(-1, p.shape[-1]) for p in prefixes]
        lengths = torch.tensor([len(p) for p in prefixes], device=prefixes[0].device)
        length = int(lengths.max())
        embeds = torch.stack([torch.nn.functional.pad(p, (0, 0, length - len(p), 0)) for p in prefixes])
        padding, positions = LeftPadding.of(lengths, first_position=0)
        padding.next_positions = padding.next_positions + self.decode_position_gap
        state = Generation(DynamicCache(config=self.paligemma.config.text_config), padding)
        mask = padding.prefill_mask(embeds.dtype) if padding.any else None
        return self._run(embeds, positions, mask, state.cache), state

    @torch.no_grad()
    def extend(self, tokens: Sequence[int], state: Generation) -> torch.Tensor:
        """Feeds one generated token per sample through the cache; returns the logits (B, V) that choose the next."""
        ids = torch.tensor([[int(t)] for t in tokens], device=self.paligemma.lm_head.weight.device)
        embeds = self.embed_text(ids)
        positions, mask = state.padding.step(embeds.dtype)
        return self._run(embeds, positions, mask, state.cache)

    def _run(self, embeds: torch.Tensor, positions: torch.Tensor, mask: torch.Tensor | None,
             cache: DynamicCache) -> torch.Tensor:
        lm = self.language_model
        hidden = embeds
        rotary = lm.rotary_emb(hidden, positions)
        for layer in lm.layers:
            hidden = layer(hidden, attention_mask=mask, position_ids=positions, past_key_values=cache,
                           use_cache=True, position_embeddings=rotary, is_causal=False)
        return self.paligemma.lm_head(lm.norm(hidden[:, -1:]))[:, -1].float()


def checkpoint_tensors(folder: Path) -> dict[str, tuple[Path, str, tuple[int, ...]]]:
    """Module key → (file, checkpoint key, shape) for every tensor of the checkpoint, read from the headers only."""
    entries = {key: (file, shape) for file in weight_files(folder) for key, shape in check_safetensors(file).items()}
    layout = "lerobot" if any(k.startswith(LEROBOT_WEIGHT_PREFIXES) for k in entries) else "paligemma"
    mapped: dict[str, tuple[Path, str, tuple[int, ...]]] = {}
    unmapped = []
    for key, (file, shape) in entries.items():
        target = _map_key(key, KEY_MAPS[layout])
        if target is None:
            unmapped.append(key)
        else:
            mapped[target] = (file, key, tuple(shape))
    if unmapped:
        raise WeightLoadError(f"{len(unmapped)} unexpected tensor(s) in {folder} ({layout} layout): "
                              f"{', '.join(sorted(unmapped)[:20])}")
    return mapped


def load_weights(model: Pi0FastModel, tensors: dict[str, tuple[Path, str, tuple[int, ...]]], layout: str,
                 device: torch.device, dtype: torch.dtype) -> None:
    """Copies the checkpoint (as ``dtype``, onto ``device``) into ``model``, checking names and shapes against the
    module's own."""
    source = ", ".join(sorted({str(file) for file, _, _ in tensors.values()})) or "the checkpoint"
    tensors = dict(tensors)
    if HEAD_KEY in tensors and EMBED_KEY in tensors:
        tensors.pop(EMBED_KEY if layout == "lerobot" else HEAD_KEY)
    tied = tensors.pop(HEAD_KEY, None) or tensors.get(EMBED_KEY)
    if tied is None:
        raise WeightLoadError(f"{source} has neither {HEAD_KEY} nor {EMBED_KEY}")
    tensors[EMBED_KEY] = tied
    check_fit(model, {k: shape for k, (_, _, shape) in tensors.items()}, source)
    state = {}
    for file in {file for file, _, _ in tensors.values()}:
        with safe_open(file, "pt", device=str(device)) as handle:
            for target, (source_file, key, _) in tensors.items():
                if source_file == file:
                    state[target] = handle.get_tensor(key).to(dtype)
    assign_state(model, state)


def check_fit(model: Pi0FastModel, shapes: dict[str, tuple[int, ...]], source: str) -> None:
    """Module key → shape of a checkpoint (the tied weight as ``embed_tokens``) against the module's own."""
    expected = {k: tuple(v.shape) for k, v in model.paligemma.state_dict().items()}
    wanted = set(expected) - {HEAD_KEY}
    missing = sorted(wanted - set(shapes))
    unexpected = sorted(set(shapes) - wanted)
    mismatched = sorted(f"{k}: checkpoint {tuple(shapes[k])} vs model {expected[k]}"
                        for k in wanted & set(shapes) if tuple(shapes[k]) != expected[k])
    problems = [f"{len(items)} {what}: {', '.join(items[:20])}" for what, items in
                (("missing", missing), ("unexpected", unexpected), ("with mismatched shapes", mismatched)) if items]
    if problems:
        raise WeightLoadError(f"{source} does not fit the π0-FAST model: " + "; ".join(problems))


def assign_state(model: Pi0FastModel, state: dict[str, torch.Tensor]) -> None:
    """Puts checked tensors (module keys, the tied weight as ``embed_tokens``) into the model as they are."""
    model.paligemma.load_state_dict(state, strict=False, assign=True)
    model.paligemma.lm_head.weight = model.language_model.embed_tokens.weight


def _map_key(key: str, rules: tuple[tuple[str, str], ...]) -> str | None:
    for source, target in rules:
        if key.startswith(source):
            return target + key[len(source):]
    return None
