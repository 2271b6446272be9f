"""``load``: an OpenVLA backbone from a checkpoint folder in the published HF layout, a Hub id, ``"tiny"`` or
``"random-full"``.

It lives apart from the adapter so that the builders of the tiny and full-size models can import the adapter without
the adapter importing them (no import cycle).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from policies.checkpoints import CheckpointFileError, resolve_checkpoint, resolve_dtype, weight_files, weight_names
from policies.openvla.configuration import OpenVLAConfig, read_config
from policies.openvla.full import build_full_policy
from policies.openvla.modeling import build_model, load_weights
from policies.openvla.policy import DEFAULT_CHECKPOINT, OpenVLAPolicy
from policies.openvla.processing import OpenVLAProcessor
from policies.openvla.tiny import build_tiny_policy

NUM_LOGITS = 256
"""The SCALE authors' ``num_logits``: the top-K of the action slice that u and the sampling see (<= 0: all of it)."""


def _processor(folder: Path, config: OpenVLAConfig, options: dict[str, Any]) -> OpenVLAProcessor:
    return OpenVLAProcessor.from_folder(folder, vocab_size=config.vocab_size, n_action_bins=config.n_action_bins,
                                        norm_stats=config.norm_stats, **options)


def load(checkpoint: str | Path = DEFAULT_CHECKPOINT, device: str | torch.device = "cpu",
         dtype: torch.dtype | str | None = None, *, unnorm_key: str | None = None, prompt: str = "openvla",
         center_crop: bool = False, num_logits: int = NUM_LOGITS) -> OpenVLAPolicy:
    """The OpenVLA backbone (a ``ChunkPredictor``) from a folder in the published ``openvla/openvla-7b`` layout (or a
    fine-tune saved in it), a Hub id (online; metadata checked before the weights are fetched), ``"tiny"`` (untrained,
    no files) or ``"random-full"`` (the published size with random weights, for timing; bfloat16 unless ``dtype``).

    ``unnorm_key``: the norm statistics to un-normalise with (None: ``bridge_orig`` if present, else the only key);
    ``prompt``: ``openvla`` (OpenVLA's prompt) or ``simplerenv`` (the bare instruction, as SimplerEnv's wrapper);
    ``center_crop``: the evaluators' 0.9-area centre crop (for checkpoints trained with crop augmentation);
    ``num_logits``: the SCALE authors' top-K cut of the action slice (<= 0: the whole slice)."""
    options = {"unnorm_key": unnorm_key, "prompt": prompt, "center_crop": center_crop, "num_logits": num_logits}
    if str(checkpoint) == "random-full":
        return build_full_policy(device=device, dtype=resolve_dtype(dtype, "bfloat16"), **options)
    if str(checkpoint) == "tiny":
        return build_tiny_policy(device=device, dtype=resolve_dtype(dtype), **options)

    def validate_metadata(folder: Path) -> None:  # before a Hub id's weights are downloaded
        config = read_config(folder)
        names = weight_names(folder)
        code = sorted(p.name for p in folder.glob("*.py"))
        if code and not names and not (folder / "tokenizer.json").is_file():
            raise CheckpointFileError(f"{folder} holds remote code ({', '.join(code)}) but no safetensors weights or "
                                      f"tokenizer.json; remote code is never run: pass a folder in the published "
                                      f"openvla-7b layout")
        _processor(folder, config, options)

    folder = resolve_checkpoint(checkpoint, validate_metadata)
    config = read_config(folder)
    weight_files(folder)  # a folder without complete safetensors weights fails here, before anything is built
    processor = _processor(folder, config, options)
    # None → the dtype the checkpoint was saved in (bfloat16 for the published one)
    model = build_model(config, device, resolve_dtype(dtype, config.stored_dtype or "float32"))
    load_weights(model, folder)
    return OpenVLAPolicy(model, processor, checkpoint=str(checkpoint))
