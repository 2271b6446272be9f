"""An openpi π0-FAST checkpoint → a LeRobot ``pi0_fast`` folder (safetensors), read without the openpi extra.

The folder is what ``PI0FastPolicy.save_pretrained`` writes in LeRobot 0.6 — ``config.json``, ``model.safetensors``
(PaliGemma under ``model.paligemma_with_expert.paligemma.``, the tied head as ``lm_head.weight``, which LeRobot copies
onto the embedding), the processor pipelines with QUANTILES normalisers holding openpi's statistics, the text and
FAST tokenizers — with two fields more (the action-tokenizer step's PaliGemma tokenizer and ``fast_skip_tokens``,
which LeRobot's save leaves to defaults that fetch ``google/paligemma-3b-pt-224``), plus ``openpi_conversion.json``:
the architecture and the openpi policy I/O, with which this project's loader reproduces the direct load bit for bit
(LeRobot ignores the file; see docs/checkpoints.md for what LeRobot then does differently).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from safetensors.torch import save_file

from policies.checkpoints import CheckpointError, is_hub_id
from policies.pi0fast.configuration import LEROBOT_WEIGHT_PREFIXES, TextArchitecture, VisionArchitecture
from policies.pi0fast.loading import load
from policies.pi0fast.modeling import EMBED_KEY
from policies.pi0fast.openpi import CONVERSION_FILE, OPENPI_EPS, conversion_record
from policies.pi0fast.policy import Pi0FastPolicy
from policies.pi0fast.presets import DEFAULT_PRESET
from policies.pi0fast.processing import ACTION_KEY, STATE_KEY

PREPROCESSOR_STATS = "policy_preprocessor_step_3_normalizer_processor.safetensors"
POSTPROCESSOR_STATS = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"
CAMERA = "observation.images.base_0_rgb"


def convert_openpi(source: str, out: Path, preset_name: str | None = None, tokenizer: str | None = None) -> Path:
    """Writes the LeRobot folder of the openpi checkpoint ``source`` (a folder, its step folder or a Hub id) to
    ``out``, which must not exist yet; it appears only once complete (written beside it, then renamed)."""
    out = Path(out)
    if out.exists():
        raise CheckpointError(f"{out} already exists; the converted folder must be new")
    settings = {"text_tokenizer": tokenizer} if tokenizer else {}
    policy = load(source, openpi_preset=preset_name, **settings)
    if policy.config.layout != "openpi":
        raise CheckpointError(f"{source} is not an openpi checkpoint (no params/ or assets/*/norm_stats.json)")
    partial = out.with_name(out.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    try:
        partial.mkdir(parents=True)
        _write_folder(policy, partial, preset_name or DEFAULT_PRESET, source)
        partial.rename(out)
    except OSError as error:  # a parent that cannot be written, a full disk: a user's to fix
        raise CheckpointError(f"cannot write the converted folder {out} ({error.strerror or error})") from None
    return out


def _write_folder(policy: Pi0FastPolicy, folder: Path, preset_name: str, source: str) -> None:
    config, model = policy.config, policy.model
    state = {LEROBOT_WEIGHT_PREFIXES[0] + key: tensor.contiguous()
             for key, tensor in model.paligemma.state_dict().items() if key != EMBED_KEY}
    save_file(state, str(folder / "model.safetensors"), metadata={"format": "pt"})
    text = model.paligemma.config.text_config
    vision = model.paligemma.config.vision_config
    record = conversion_record(config, _text(text), _vision(vision, config.image_size), preset_name, source)
    _write_json(folder / CONVERSION_FILE, record)
    _write_json(folder / "config.json", _lerobot_config(policy))
    stats = policy.normalizer.stats
    save_file({f"{key}.{name}": value.contiguous() for key in (STATE_KEY, ACTION_KEY)
               for name, value in stats[key].items()}, str(folder / PREPROCESSOR_STATS))
    save_file({f"{ACTION_KEY}.{name}": value.contiguous() for name, value in stats[ACTION_KEY].items()},
              str(folder / POSTPROCESSOR_STATS))
    features = _features(config)
    text_name, fast_name = _lerobot_tokenizer_names(config)
    norm_map = {"VISUAL": "IDENTITY", **config.normalization}
    normaliser = {"eps": OPENPI_EPS, "features": features, "norm_map": norm_map}
    _write_json(folder / "policy_preprocessor.json", {"name": "policy_preprocessor", "steps": [
        {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
        {"registry_name": "to_batch_processor", "config": {}},
        {"registry_name": "relative_actions_processor", "config": {"enabled": False, "exclude_joints": ["gripper"],
                                                                    "action_names": None}},
        {"registry_name": "normalizer_processor", "config": normaliser, "state_file": PREPROCESSOR_STATS},
        {"registry_name": "pi0_fast_prepare_state_tokenizer_processor_step", "config": {}},
        {"registry_name": "tokenizer_processor", "config": {
            "max_length": config.tokenizer_max_length, "task_key": "task", "padding_side": "right",
            "padding": "max_length", "truncation": True, "tokenizer_name": text_name}},
        {"registry_name": "action_tokenizer_processor", "config": {
            "trust_remote_code": True, "max_action_tokens": 256, "action_tokenizer_name": fast_name,
            "fast_skip_tokens": config.fast_skip_tokens, "paligemma_tokenizer_name": text_name}},
        {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}},
    ]})
    _write_json(folder / "policy_postprocessor.json", {"name": "policy_postprocessor", "steps": [
        {"registry_name": "unnormalizer_processor",
         "config": {**normaliser, "features": {ACTION_KEY: features[ACTION_KEY]}}, "state_file": POSTPROCESSOR_STATS},
        {"registry_name": "absolute_actions_processor", "config": {"enabled": False}},
        {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}},
    ]})
    (folder / "text_tokenizer").mkdir()
    policy.text.tokenizer.save(str(folder / "text_tokenizer" / "tokenizer.json"))
    _write_json(folder / "text_tokenizer" / "tokenizer_config.json", {
        "tokenizer_class": "TokenizersBackend", "backend": "tokenizers", "bos_token": "<bos>", "eos_token": "<eos>",
        "pad_token": "<pad>", "unk_token": "<unk>", "add_bos_token": True, "add_eos_token": False,
        "clean_up_tokenization_spaces": False, "padding_side": "right"})
    policy.fast.save_pretrained(folder / "fast_tokenizer")


def _lerobot_tokenizer_names(config) -> tuple[str, str]:
    """The text and FAST tokenizers as LeRobot's config and pipelines name them: the Hub ids the conversion fetched
    them from (LeRobot loads the FAST processor only as that repository's remote code), else the folder's own
    copies, which transformers resolves from the working directory (our loader reads them from the folder)."""
    return tuple(name if is_hub_id(name) else own
                 for name, own in ((config.text_tokenizer, "text_tokenizer"), (config.action_tokenizer, "fast_tokenizer")))


def _features(config) -> dict:
    return {CAMERA: {"type": "VISUAL", "shape": [3, config.image_size, config.image_size]},
            STATE_KEY: {"type": "STATE", "shape": [config.state_dim]},
            ACTION_KEY: {"type": "ACTION", "shape": [config.action_dim]}}


def _lerobot_config(policy: Pi0FastPolicy) -> dict:
    """LeRobot 0.6's ``PI0FastConfig`` fields (as its ``save_pretrained`` writes them) for this policy."""
    config = policy.config
    features = _features(config)
    text_name, fast_name = _lerobot_tokenizer_names(config)
    return {
        "type": "pi0_fast", "n_obs_steps": 1,
        "input_features": {CAMERA: features[CAMERA], STATE_KEY: features[STATE_KEY]},
        "output_features": {ACTION_KEY: features[ACTION_KEY]},
        "device": "cpu", "use_amp": False, "use_peft": False, "push_to_hub": False, "repo_id": None,
        "private": None, "tags": None, "license": None, "pretrained_path": None, "pretrained_revision": None,
        "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m", "dtype": config.dtype,
        "chunk_size": config.chunk_size, "n_action_steps": config.chunk_size, "max_state_dim": 32,
        "max_action_dim": 32, "max_action_tokens": 256, "use_relative_actions": False,
        "relative_exclude_joints": ["gripper"], "action_feature_names": None, "rtc_config": None,
        "image_resolution": [config.image_size, config.image_size], "empty_cameras": config.padding_cameras,
        "tokenizer_max_length": config.tokenizer_max_length, "text_tokenizer_name": text_name,
        "action_tokenizer_name": fast_name, "temperature": 0.0,
        "max_decoding_steps": config.max_decoding_steps, "fast_skip_tokens": config.fast_skip_tokens,
        "validate_action_token_prefix": config.validate_action_prefix, "use_kv_cache": True,
        "normalization_mapping": {"VISUAL": "IDENTITY", **config.normalization},
        "gradient_checkpointing": False, "compile_model": False, "compile_mode": "max-autotune",
        "optimizer_lr": 2.5e-05, "optimizer_betas": [0.9, 0.95], "optimizer_eps": 1e-08,
        "optimizer_weight_decay": 0.01, "optimizer_grad_clip_norm": 1.0, "scheduler_warmup_steps": 1000,
        "scheduler_decay_steps": 30000, "scheduler_decay_lr": 2.5e-06,
    }


def _text(config) -> TextArchitecture:
    return TextArchitecture(width=config.hidden_size, depth=config.num_hidden_layers, mlp_dim=config.intermediate_size,
                            num_heads=config.num_attention_heads, num_kv_heads=config.num_key_value_heads,
                            head_dim=config.head_dim)


def _vision(config, image_size: int) -> VisionArchitecture:
    return VisionArchitecture(hidden_size=config.hidden_size, num_layers=config.num_hidden_layers,
                              intermediate_size=config.intermediate_size, num_heads=config.num_attention_heads,
                              patch_size=config.patch_size, image_size=image_size)


def _write_json(path: Path, value: dict) -> None:
    path.write_text(json.dumps(value, indent=2) + "\n", encoding="utf-8")
