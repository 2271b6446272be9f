"""π0-FAST inputs and outputs: image pixels, the text prompt with the discretised state, (un)normalisation.

Arithmetic follows LeRobot's pipeline (float32 torch for normalisation, ``np.digitize`` for the state bins), so the
port reproduces its prompts and actions exactly.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file
from tokenizers import Tokenizer

from policies.checkpoints import (
    CheckpointError,
    CheckpointFileError,
    check_safetensors,
    read_json_object,
    read_tokenizer,
    require_file,
)
from policies.pi0fast.configuration import NORMALIZATION_MODES

logger = logging.getLogger(__name__)

STATE_KEY = "observation.state"
ACTION_KEY = "action"
FEATURE_TYPES = {STATE_KEY: "STATE", ACTION_KEY: "ACTION"}
PIPELINE_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")
STATE_BINS = 256
ACTION_PREFIX = "Action: "
ACTION_END = "|"


def image_pixels(image: np.ndarray, size: int, resize: str = "area") -> torch.Tensor:
    """uint8 RGB (H, W, 3) → (1, 3, size, size) float32 in [-1, 1].

    A frame of another size is resized with OpenCV's area filter (``resize="area"``), as the community SIMPLER
    wrappers do before LeRobot or openpi's server see it (their own resize-with-pad then never runs), or with
    openpi's ``resize_with_pad`` (``"pad"``: PIL bilinear keeping the aspect ratio, centred on black).
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"the image must be uint8 RGB (H, W, 3), got dtype {image.dtype} and shape {image.shape}")
    if image.shape[:2] != (size, size):
        image = resize_with_pad(image, size) if resize == "pad" else cv2.resize(image, (size, size),
                                                                                 interpolation=cv2.INTER_AREA)
    unit = torch.from_numpy(image / 255.0).float().permute(2, 0, 1)[None]
    return unit * 2.0 - 1.0


def resize_with_pad(image: np.ndarray, size: int) -> np.ndarray:
    """openpi_client's ``image_tools.resize_with_pad`` for one square target, step for step."""
    height, width = image.shape[:2]
    ratio = max(width / size, height / size)
    resized_height, resized_width = int(height / ratio), int(width / ratio)
    resized = Image.fromarray(image).resize((resized_width, resized_height), resample=Image.BILINEAR)
    canvas = Image.new(resized.mode, (size, size), 0)
    canvas.paste(resized, (max(0, int((size - resized_width) / 2)), max(0, int((size - resized_height) / 2))))
    return np.asarray(canvas)


def discretize_state(normalized: np.ndarray) -> np.ndarray:
    """256 bins over [-1, 1], unclipped as in openpi/LeRobot: below −1 gives −1, at or above the last edge 255."""
    return np.digitize(normalized, np.linspace(-1, 1, STATE_BINS + 1)[:-1]) - 1


def prompt_text(instruction: str, state_bins: np.ndarray, prompt_format: str) -> str:
    """The prefix text; see ``policies.pi0fast.configuration`` for the two formats."""
    if not isinstance(instruction, str):
        raise ValueError(f"the instruction must be a string, got {type(instruction).__name__}")
    if prompt_format == "openpi":
        task = instruction.lower().strip().replace("_", " ")
    else:
        task = instruction.strip().replace("_", " ").replace("\n", " ")
    return f"Task: {task}, State: {' '.join(map(str, state_bins.tolist()))};\n"


class TextTokenizer:
    """The PaliGemma text tokenizer (a ``tokenizers`` ``tokenizer.json``), with the ids π0-FAST needs."""

    def __init__(self, tokenizer: Tokenizer):
        self.tokenizer = tokenizer
        ids = {name: tokenizer.token_to_id(name) for name in ("<bos>", "<eos>", "<pad>")}
        absent = [name for name, i in ids.items() if i is None]
        if absent:
            raise ValueError(f"the text tokenizer lacks the special token(s) {', '.join(absent)}")
        self.bos_id, self.eos_id, self.pad_id = ids["<bos>"], ids["<eos>"], ids["<pad>"]
        self.action_prefix_ids = self.encode(ACTION_PREFIX)
        end = self.encode(ACTION_END)
        if len(end) != 1 or not self.action_prefix_ids:
            raise ValueError(f"the text tokenizer must spell {ACTION_END!r} as one token and {ACTION_PREFIX!r} as "
                             f"at least one; got {end} and {self.action_prefix_ids}")
        self.end_id = end[0]

    @classmethod
    def from_folder(cls, folder: Path) -> TextTokenizer:
        path = folder / "tokenizer.json"
        tokenizer = read_tokenizer(path, "the PaliGemma text tokenizer (tokenizer.json)")
        try:
            return cls(tokenizer)
        except ValueError as error:
            raise CheckpointFileError(f"{path}: {error}") from None

    def encode(self, text: str) -> list[int]:
        return self.tokenizer.encode(text, add_special_tokens=False).ids

    def prompt_ids(self, text: str, max_length: int) -> tuple[list[int], list[bool]]:
        """BOS + tokens, truncated to and right-padded up to ``max_length``; with the validity mask."""
        ids = [self.bos_id, *self.encode(text)]
        if len(ids) > max_length:
            logger.warning("π0-FAST prompt of %d tokens truncated to tokenizer_max_length=%d: %r", len(ids),
                           max_length, text)
            ids = ids[:max_length]
        padding = max_length - len(ids)
        return ids + [self.pad_id] * padding, [True] * len(ids) + [False] * padding


_REQUIRED_STATS = {"MEAN_STD": ("mean", "std"), "MIN_MAX": ("min", "max"), "QUANTILES": ("q01", "q99"),
                   "QUANTILE10": ("q10", "q90")}


NORMALIZER_CONVENTIONS = ("lerobot", "openpi")


@dataclass
class Normalizer:
    """The normaliser for the state and the action: ``modes`` by feature type, ``stats`` by feature key.

    ``convention="lerobot"`` is LeRobot's arithmetic (float32, ``eps`` replaces a zero span); ``"openpi"`` is
    openpi's (``(x − q01) / (q99 − q01 + eps) · 2 − 1`` with eps 1e-6 always added, in float64 as its numpy
    transforms run, so float64 comes out; statistics longer than the values are cut to them, shorter ones leave the extra dims as they are).
    """

    modes: dict[str, str]
    stats: dict[str, dict[str, torch.Tensor]]
    eps: float = 1e-8
    convention: str = "lerobot"

    def __post_init__(self):
        if self.convention not in NORMALIZER_CONVENTIONS:
            raise ValueError(f"unknown normaliser convention {self.convention!r}; choose from "
                             f"{', '.join(NORMALIZER_CONVENTIONS)}")
        for key, kind in FEATURE_TYPES.items():
            mode = self.modes.get(kind, "IDENTITY")
            if mode not in NORMALIZATION_MODES:
                raise ValueError(f"unknown {kind} normalisation {mode!r}; choose from {', '.join(NORMALIZATION_MODES)}")
            absent = [s for s in _REQUIRED_STATS.get(mode, ()) if s not in self.stats.get(key, {})]
            if absent:
                raise ValueError(f"{mode} normalisation of {key} needs the statistic(s) {', '.join(absent)}, which "
                                 f"the checkpoint does not have (it has {sorted(self.stats.get(key, {}))})")

    @classmethod
    def identity(cls) -> Normalizer:
        return cls({}, {})

    @classmethod
    def from_lerobot(cls, folder: Path, convention: str = "lerobot") -> Normalizer | None:
        """The normaliser of ``policy_preprocessor.json`` (state) and ``policy_postprocessor.json`` (action), or
        None when the folder has neither.

        As in LeRobot, only the features a step lists in its ``features`` are normalised; the others pass through
        unchanged (``lerobot/pi0fast-base`` ships ``"features": {}`` and no statistics file)."""
        sides = [(folder / PIPELINE_FILES[0], "normalizer_processor", STATE_KEY),
                 (folder / PIPELINE_FILES[1], "unnormalizer_processor", ACTION_KEY)]
        steps = [_processor_step(path, name) for path, name, _ in sides]
        if all(step is None for step in steps):
            return None
        norm_maps = {str(path.name): step["config"].get("norm_map") for (path, _, _), step in zip(sides, steps,
                                                                                                  strict=True) if step}
        if len(norm_maps) == 2 and len({json.dumps(m, sort_keys=True) for m in norm_maps.values()}) > 1:
            raise CheckpointError(f"the pre- and post-processor of {folder} disagree on the normalisation: "
                                  f"{' vs '.join(map(str, norm_maps.values()))}")
        modes, stats, eps = {}, {}, 1e-8
        for (path, _, key), step in zip(sides, steps, strict=True):
            if step is None or key not in step["config"].get("features", {key: None}):
                continue
            kind = FEATURE_TYPES[key]
            modes[kind] = (step["config"].get("norm_map") or {}).get(kind, "IDENTITY")
            if modes[kind] != "IDENTITY":
                stats[key] = _load_stats(folder, path, step).get(key, {})
            eps = float(step["config"].get("eps", eps))
        try:
            return cls(modes, stats, eps, convention)
        except ValueError as error:
            raise CheckpointError(f"{folder}: {error}") from None

    @property
    def has_action_statistics(self) -> bool:
        return self.modes.get(FEATURE_TYPES[ACTION_KEY], "IDENTITY") != "IDENTITY"

    def normalize(self, key: str, values: torch.Tensor) -> torch.Tensor:
        return self._apply(key, values, inverse=False)

    def unnormalize(self, key: str, values: torch.Tensor) -> torch.Tensor:
        return self._apply(key, values, inverse=True)

    def _apply(self, key: str, x: torch.Tensor, inverse: bool) -> torch.Tensor:
        mode = self.modes.get(FEATURE_TYPES[key], "IDENTITY")
        if mode == "IDENTITY":
            return x
        if self.convention == "openpi":
            return self._apply_openpi(key, x, mode, inverse)
        stats = {name: t.to(x.device, x.dtype) for name, t in self.stats[key].items()}
        if mode == "MEAN_STD":
            mean, std = stats["mean"], stats["std"]
            return x * std + mean if inverse else (x - mean) / (std + self.eps)
        low, high = (stats[name] for name in _REQUIRED_STATS[mode])
        span = high - low
        span = torch.where(span == 0, torch.tensor(self.eps, dtype=x.dtype, device=x.device), span)
        if mode == "MIN_MAX":
            return (x + 1) / 2 * span + low if inverse else 2 * (x - low) / span - 1
        return (x + 1.0) * span / 2.0 + low if inverse else 2.0 * (x - low) / span - 1.0

    def _apply_openpi(self, key: str, x: torch.Tensor, mode: str, inverse: bool) -> torch.Tensor:
        """openpi's ``Normalize`` / ``Unnormalize`` (transforms.py) for quantile or z-score statistics."""
        if mode not in ("QUANTILES", "MEAN_STD"):
            raise ValueError(f"openpi normalises with QUANTILES or MEAN_STD, not {mode}")
        low, high = (self.stats[key][name].double() for name in _REQUIRED_STATS[mode])
        dims = min(len(low), x.shape[-1])
        low, high, values = low[:dims], high[:dims], x.double()
        head = values[..., :dims]
        if mode == "QUANTILES":
            head = (head + 1.0) / 2.0 * (high - low + self.eps) + low if inverse else \
                (head - low) / (high - low + self.eps) * 2.0 - 1.0
        else:  # low, high = mean, std
            head = head * (high + self.eps) + low if inverse else (head - low) / (high + self.eps)
        return torch.cat([head, values[..., dims:]], dim=-1)


def _processor_step(path: Path, registry_name: str) -> dict | None:
    if not path.is_file():
        return None
    steps = read_json_object(path, "a LeRobot processor pipeline").get("steps", [])
    if not isinstance(steps, list) or not all(isinstance(step, dict) for step in steps):
        raise CheckpointFileError(f"{path}: 'steps' must be a list of processor step objects")
    step = next((s for s in steps if s.get("registry_name") == registry_name), None)
    if step is not None and not isinstance(step.get("config", {}), dict):
        raise CheckpointFileError(f"{path}: the {registry_name} step's 'config' must be an object")
    return None if step is None else {**step, "config": step.get("config", {})}


def _load_stats(folder: Path, pipeline: Path, step: dict) -> dict[str, dict[str, torch.Tensor]]:
    name = step.get("state_file")
    if not name:
        raise CheckpointFileError(f"{pipeline}: the {step['registry_name']} step normalises features but names no "
                                  f"statistics file ('state_file')")
    path = require_file(folder / name, f"the {step['registry_name']} statistics named in {pipeline.name}")
    check_safetensors(path)
    stats: dict[str, dict[str, torch.Tensor]] = {}
    for flat, tensor in load_file(str(path)).items():
        key, stat = flat.rsplit(".", 1)
        stats.setdefault(key, {})[stat] = tensor if tensor.dtype == torch.float64 else tensor.float()
    return stats
