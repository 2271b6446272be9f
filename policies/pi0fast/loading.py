"""``load``: a π0-FAST policy from a LeRobot or PaliGemma folder, a Hub id, ``"tiny"`` or ``"random-full"``.

It lives apart from the adapter so that the builders of the tiny and full-size models can import the adapter without
the adapter importing them (no import cycle).
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from policies.checkpoints import (
    TOKENIZER_FILES,
    CheckpointError,
    read_json_object,
    resolve_checkpoint,
    resolve_dtype,
    weight_names,
)
from policies.pi0fast.configuration import check_config_kind, read_config
from policies.pi0fast.fast_tokenizer import FASTTokenizer
from policies.pi0fast.full import build_full_policy
from policies.pi0fast.modeling import Pi0FastModel, checkpoint_tensors, load_weights
from policies.pi0fast.policy import DEFAULT_CHECKPOINT, Pi0FastPolicy
from policies.pi0fast.processing import PIPELINE_FILES, Normalizer, TextTokenizer
from policies.pi0fast.tiny import tiny_policy

logger = logging.getLogger(__name__)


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
        return build_full_policy(device=device, dtype=resolve_dtype(dtype, "bfloat16"), execute_steps=execute_steps,
                                 **settings)
    if checkpoint == "tiny":
        return tiny_policy(device=device, dtype=dtype, execute_steps=execute_steps, **settings)
    folder = resolve_checkpoint(checkpoint, _validate_metadata)
    tensors = checkpoint_tensors(folder)
    config = read_config(folder, {key: shape for key, (_, _, shape) in tensors.items()})
    config = config.with_overrides(**settings) if settings else config
    torch_dtype = resolve_dtype(dtype, config.dtype)
    target = torch.device(device)
    model = Pi0FastModel(config, initialise=False)
    load_weights(model, tensors, config.layout, target, torch_dtype)
    model.set_dtype(torch_dtype)
    model.to(target)
    normalizer = Normalizer.from_lerobot(folder) or Normalizer.identity()
    if not normalizer.has_action_statistics:
        logger.warning("π0-FAST: %s has no action statistics; its actions are executed un-normalised as the model "
                       "outputs them (a Bridge policy needs the statistics it was trained with)", folder)
    return Pi0FastPolicy(model, config, TextTokenizer.from_folder(_companion(folder, config.text_tokenizer)),
                         _fast_tokenizer(_companion(folder, config.action_tokenizer)), normalizer,
                         checkpoint=str(checkpoint), execute_steps=execute_steps)


def _validate_metadata(folder: Path) -> None:
    """What can be checked before a Hub id's weights (and normaliser statistics) are downloaded: the config's kind,
    the safetensors index and the processor pipelines' JSON."""
    check_config_kind(folder / "config.json")
    weight_names(folder)
    for pipeline in PIPELINE_FILES:
        if (folder / pipeline).is_file():
            read_json_object(folder / pipeline, "a LeRobot processor pipeline")


def _fast_tokenizer(folder: Path) -> FASTTokenizer:
    try:
        return FASTTokenizer.from_pretrained(folder)
    except (OSError, ValueError) as error:
        raise CheckpointError(f"the FAST action tokenizer in {folder} cannot be loaded: {error}") from None


def _companion(folder: Path, name: str) -> Path:
    """A tokenizer named in the config: a folder inside the checkpoint (or any local path), else a hub id of which
    only the tokenizer files are fetched."""
    for candidate in (folder / name, Path(name).expanduser()):
        if candidate.is_dir():
            return candidate
    return resolve_checkpoint(name, metadata=TOKENIZER_FILES, weights=())
