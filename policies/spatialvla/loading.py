"""``load``: a SpatialVLA policy from a checkpoint folder, a Hub id, ``"tiny"`` or ``"random-full"``.

It lives apart from the adapter so that the builders of the tiny and full-size models can import the adapter without
the adapter importing them (no import cycle).
"""

from __future__ import annotations

from pathlib import Path

import torch

from policies.checkpoints import CheckpointError, resolve_checkpoint, resolve_dtype, weight_files, weight_names
from policies.spatialvla.configuration import read_config
from policies.spatialvla.full import build_full_policy
from policies.spatialvla.modeling import build_model, load_weights
from policies.spatialvla.policy import DEFAULT_CHECKPOINT, SpatialVLAPolicy
from policies.spatialvla.processing import DEFAULT_UNNORM_KEY, SpatialVLAProcessor
from policies.spatialvla.tiny import build_tiny_policy

SHIPPED_FOLDER = Path(__file__).resolve().parents[2] / "checkpoints"
SHIPPED_CHECKPOINTS = ("imitation-carrot",)
"""Checkpoints trained here by imitation of the scripted expert (``simpler_scale.imitation``), shipped in the
repository's top-level ``checkpoints/`` folder (not in the wheel); their recipes and logs are in docs/imitation/."""


def shipped_folder(checkpoint: str | Path) -> Path | None:
    """The folder of the shipped checkpoint named ``checkpoint``, else None (so a name wins over a folder of that
    name in the working directory, wherever a checkpoint is named)."""
    if str(checkpoint) not in SHIPPED_CHECKPOINTS:
        return None
    folder = SHIPPED_FOLDER / str(checkpoint)
    if not folder.is_dir():
        raise CheckpointError(f"{checkpoint} is shipped in the repository's checkpoints/ folder, which this "
                              f"installation lacks ({SHIPPED_FOLDER}); run from a clone of the repository or pass "
                              f"the checkpoint's folder")
    return folder


def load(checkpoint: str | Path = DEFAULT_CHECKPOINT, device: str | torch.device = "cpu",
         dtype: torch.dtype | str | None = None, *, unnorm_key: str = DEFAULT_UNNORM_KEY) -> SpatialVLAPolicy:
    """The SpatialVLA backbone (a ``ChunkPredictor``) from a checkpoint folder, a Hub id (online), ``"tiny"``
    (untrained, no files), ``"random-full"`` (the full-size architecture with random weights, for timing; bfloat16
    unless ``dtype``) or a shipped checkpoint by name (``SHIPPED_CHECKPOINTS``)."""
    if str(checkpoint) == "random-full":
        return build_full_policy(device=device, dtype=resolve_dtype(dtype, "bfloat16"), unnorm_key=unnorm_key)
    if str(checkpoint) == "tiny":
        return build_tiny_policy(device=device, dtype=resolve_dtype(dtype), unnorm_key=unnorm_key)
    def validate_metadata(folder: Path) -> None:  # before a Hub id's weights are downloaded
        config = read_config(folder)
        weight_names(folder)
        SpatialVLAProcessor.from_folder(folder, bos_token_id=config.bos_token_id, unnorm_key=unnorm_key)

    folder = shipped_folder(checkpoint) or resolve_checkpoint(checkpoint, validate_metadata)
    config = read_config(folder)
    weight_files(folder)  # a folder without complete safetensors weights fails here, before anything is built
    processor = SpatialVLAProcessor.from_folder(folder, bos_token_id=config.bos_token_id, unnorm_key=unnorm_key)
    # None → the dtype the checkpoint was saved in (bfloat16 for the official ones, as SIMPLER runs them)
    model = build_model(config, device, resolve_dtype(dtype, config.stored_dtype or "float32"))
    load_weights(model, folder)
    return SpatialVLAPolicy(model, processor, checkpoint=str(checkpoint))
