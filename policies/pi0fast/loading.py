"""``load``: a π0-FAST policy from a LeRobot or PaliGemma folder, a Hub id, ``"tiny"`` or ``"random-full"``.

It lives apart from the adapter so that the builders of the tiny and full-size models can import the adapter without
the adapter importing them (no import cycle).
"""

from __future__ import annotations

import logging
from functools import partial
from pathlib import Path

import torch

from policies.checkpoints import (
    OPENPI_FILES,
    TOKENIZER_FILES,
    WEIGHT_FILES,
    CheckpointError,
    read_json_object,
    resolve_checkpoint,
    resolve_dtype,
    weight_names,
)
from policies.pi0fast.configuration import Pi0FastConfig, check_config_kind, read_config
from policies.pi0fast.fast_tokenizer import FASTTokenizer
from policies.pi0fast.full import build_full_policy
from policies.pi0fast.modeling import Pi0FastModel, assign_state, check_fit, checkpoint_tensors, load_weights
from policies.pi0fast.openpi import (
    LLM,
    OPENPI_EPS,
    check_tree,
    converted_config,
    norm_stats_file,
    openpi_config,
    paligemma_state,
    read_norm_stats,
    read_params,
    step_folder,
)
from policies.pi0fast.policy import DEFAULT_CHECKPOINT, Pi0FastPolicy
from policies.pi0fast.presets import preset
from policies.pi0fast.processing import ACTION_KEY, PIPELINE_FILES, STATE_KEY, Normalizer, TextTokenizer
from policies.pi0fast.tiny import tiny_policy

logger = logging.getLogger(__name__)


def load(checkpoint: str | None = DEFAULT_CHECKPOINT, device: str = "cpu", dtype: str | torch.dtype | None = None,
         *, execute_steps: int = 4, openpi_preset: str | None = None, **settings) -> Pi0FastPolicy:
    """A π0-FAST policy from a checkpoint folder (LeRobot, plain PaliGemma, openpi or one converted from openpi), a
    hub id, "tiny" (untrained, built without files) or "random-full" (PaliGemma-3B sizes, random weights; bfloat16
    unless ``dtype``).

    ``settings`` override ``Pi0FastConfig`` fields (e.g. ``prompt_format="openpi"``, ``text_tokenizer=PATH|HUB_ID``);
    ``openpi_preset`` names an openpi checkpoint's policy I/O (``policies.pi0fast.presets``, default ``bridge``);
    ``dtype`` None keeps the checkpoint's.
    """
    if checkpoint is None:
        raise ValueError("π0-FAST has no default checkpoint (no Bridge-tuned one is published in LeRobot's layout); "
                         "pass a local folder, a hub id, or 'tiny' for the untrained tiny model")
    if checkpoint == "random-full":  # the full-size architecture with random weights, for timing
        return build_full_policy(device=device, dtype=resolve_dtype(dtype, "bfloat16"), execute_steps=execute_steps,
                                 **settings)
    if checkpoint == "tiny":
        return tiny_policy(device=device, dtype=dtype, execute_steps=execute_steps, **settings)
    folder = resolve_checkpoint(checkpoint, partial(_validate_metadata, preset_name=openpi_preset),
                                weights=_weight_patterns)
    step = step_folder(folder)
    if step is not None:
        return _load_openpi(folder, step, str(checkpoint), device, dtype, execute_steps, openpi_preset, settings)
    if openpi_preset is not None:
        raise CheckpointError(f"openpi_preset={openpi_preset!r} applies to openpi checkpoints; {folder} is not one")
    tensors = checkpoint_tensors(folder)
    converted = converted_config(folder)
    config = converted or read_config(folder, {key: shape for key, (_, _, shape) in tensors.items()})
    config = config.with_overrides(**settings) if settings else config
    torch_dtype = resolve_dtype(dtype, config.dtype)
    target = torch.device(device)
    model = Pi0FastModel(config, initialise=False)
    load_weights(model, tensors, config.layout, target, torch_dtype)
    model.set_dtype(torch_dtype)
    model.to(target)
    normalizer = Normalizer.from_lerobot(folder, "openpi" if converted else "lerobot") or Normalizer.identity()
    return _policy(folder, model, config, normalizer, str(checkpoint), execute_steps)


def _policy(folder: Path, model: Pi0FastModel, config: Pi0FastConfig, normalizer: Normalizer, checkpoint: str,
            execute_steps: int) -> Pi0FastPolicy:
    if not normalizer.has_action_statistics:
        logger.warning("π0-FAST: %s has no action statistics; its actions are executed un-normalised as the model "
                       "outputs them (a Bridge policy needs the statistics it was trained with)", folder)
    return Pi0FastPolicy(model, config, TextTokenizer.from_folder(_companion(folder, config.text_tokenizer)),
                         _fast_tokenizer(_companion(folder, config.action_tokenizer)), normalizer,
                         checkpoint=checkpoint, execute_steps=execute_steps)


def _load_openpi(folder: Path, step: Path, checkpoint: str, device: str, dtype: str | torch.dtype | None,
                 execute_steps: int, preset_name: str | None, settings: dict) -> Pi0FastPolicy:
    """An openpi checkpoint: weights from the orbax tree, statistics from its assets, I/O from the preset.

    Tokenizer folders ``text_tokenizer/`` / ``fast_tokenizer/`` beside the step folders replace the preset's Hub
    tokenizers (openpi checkpoints hold none; openpi downloads them at run time); settings override both."""
    policy_io = preset(preset_name)
    stats_file = norm_stats_file(step, policy_io.asset_id)
    leaves = read_params(step)
    text, vision, vocab = check_tree({name: tuple(leaf.shape) for name, leaf in leaves.items()})
    config = openpi_config(text, vision, vocab, policy_io, str(leaves[f"{LLM}embedder/input_embedding"].dtype)
                           .removeprefix("torch."))
    bundled = {setting: name for setting, name in _BUNDLED.items() if (folder / name).is_dir()}
    config = config.with_overrides(**{**bundled, **settings})
    stats = read_norm_stats(stats_file, {"state": config.state_dim, "actions": config.action_dim})
    normalizer = Normalizer(dict(config.normalization), {STATE_KEY: stats["state"], ACTION_KEY: stats["actions"]},
                            eps=OPENPI_EPS, convention="openpi")
    torch_dtype = resolve_dtype(dtype, config.dtype)
    model = Pi0FastModel(config, initialise=False)
    state = paligemma_state(leaves, text)
    check_fit(model, {k: tuple(v.shape) for k, v in state.items()}, str(step / "params"))
    assign_state(model, {k: v.to(device=device, dtype=torch_dtype) for k, v in state.items()})
    model.set_dtype(torch_dtype)
    model.to(torch.device(device))
    return _policy(folder, model, config, normalizer, checkpoint, execute_steps)


_BUNDLED = {"text_tokenizer": "text_tokenizer", "action_tokenizer": "fast_tokenizer"}


def _weight_patterns(folder: Path) -> tuple[str, ...]:
    """What a Hub id's second pass fetches: an openpi checkpoint's params/ and assets/ (never its multi-GB
    train_state/), else the safetensors weights."""
    return OPENPI_FILES if step_folder(folder) is not None else WEIGHT_FILES


def _validate_metadata(folder: Path, preset_name: str | None = None) -> None:
    """What can be checked before a Hub id's weights (and normaliser statistics) are downloaded: the config's kind,
    the safetensors index and the processor pipelines' JSON; for an openpi checkpoint, its statistics."""
    step = step_folder(folder)
    if step is not None:
        norm_stats_file(step, preset(preset_name).asset_id)
        return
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
