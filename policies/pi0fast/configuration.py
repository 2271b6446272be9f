"""π0-FAST settings: the network architecture and the policy's I/O, read from a checkpoint folder.

Two layouts are understood:

- **LeRobot** (``config.json`` with ``"type": "pi0_fast"``, as ``PI0FastPolicy.save_pretrained`` writes it, plus
  ``policy_preprocessor.json`` / ``policy_postprocessor.json`` and their normaliser safetensors). LeRobot's config
  names a Gemma variant but no vision sizes (it hard-codes SigLIP-so400m), so the architecture is taken from the
  weights: their shapes must match one of the known variants below (the named one first). Behaviour follows LeRobot
  0.6.1, the version the parity fixture was made with.
- **Plain PaliGemma** (a transformers ``config.json`` with ``"model_type": "paligemma"``): the architecture is that
  config; the policy follows openpi. Its normalisation statistics are read from LeRobot normaliser files when the
  folder has them; otherwise actions stay in the model's normalised space (a warning says so).

Prompt formats (``prompt_format``), the one real difference between the two π0-FAST implementations:

- ``"openpi"``: ``BOS + "Task: {instruction, lower-cased}, State: {bins};\\n"``; generation continues right after
  the prompt (the model writes ``"Action: " … "|"``); a decode of the wrong length gives zeros (strict FAST
  decoding).
- ``"lerobot"`` (LeRobot 0.6.1): the instruction keeps its case; the prompt is right-padded to
  ``tokenizer_max_length`` and a second BOS follows the padding, from which generation starts; FAST decoding is
  relaxed (zero-pad / truncate to the chunk's length). Pads take no position and no attention, so the port drops
  them, which is exactly equivalent.

One camera: the frame feeds the first VISUAL feature. LeRobot fills further cameras with blank images whose tokens
are masked out (no position, no attention), so leaving them out is exactly equivalent. FAST chunks are decoded with
``chunk_size`` steps, the length they were encoded with (LeRobot 0.6.1 passes ``n_action_steps``, equal to it in
the fixture).

Both scale text embeddings by √width (Gemma's convention; under transformers 5.x LeRobot gets it from the
embedding module itself — the parity fixture's logits agree only with it).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

from transformers import GemmaConfig, PaliGemmaConfig, SiglipVisionConfig

from policies.checkpoints import CheckpointError, read_json_object

logger = logging.getLogger(__name__)

PROMPT_FORMATS = ("openpi", "lerobot")
IMAGE_RESIZES = ("area", "pad")
NORMALIZATION_MODES = ("IDENTITY", "MEAN_STD", "MIN_MAX", "QUANTILES", "QUANTILE10")
PALIGEMMA_VOCAB = 257152
LEROBOT_WEIGHT_PREFIXES = ("model.paligemma_with_expert.paligemma.", "paligemma_with_expert.paligemma.")
"""The PaliGemma part of a LeRobot π0-FAST state dict, with and without the ``model.`` root its loader adds."""


class Pi0FastConfigError(CheckpointError):
    """A checkpoint whose config.json is not a π0-FAST (LeRobot) or PaliGemma config, or does not fit its weights."""


@dataclass(frozen=True)
class TextArchitecture:
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int

    def signature(self) -> tuple[int, ...]:
        """What the weight shapes reveal: width, depth, MLP size, query rows, key rows."""
        return (self.width, self.depth, self.mlp_dim, self.num_heads * self.head_dim, self.num_kv_heads * self.head_dim)


@dataclass(frozen=True)
class VisionArchitecture:
    hidden_size: int
    num_layers: int
    intermediate_size: int
    num_heads: int
    patch_size: int = 14
    image_size: int = 224

    def signature(self) -> tuple[int, ...]:
        return (self.hidden_size, self.num_layers, self.intermediate_size, self.patch_size, self.image_size)


TEXT_VARIANTS = {
    "gemma_2b": TextArchitecture(width=2048, depth=18, mlp_dim=16384, num_heads=8, num_kv_heads=1, head_dim=256),
    "gemma_300m": TextArchitecture(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
    "tiny": TextArchitecture(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16),
}
VISION_VARIANTS = {
    "siglip_so400m": VisionArchitecture(hidden_size=1152, num_layers=27, intermediate_size=4304, num_heads=16),
    "tiny": VisionArchitecture(hidden_size=32, num_layers=1, intermediate_size=64, num_heads=2),
}
"""Known architectures. Head counts cannot be read from weights, so a checkpoint must match one of these exactly;
"tiny" is this project's untrained test model (and the parity fixture's)."""


@dataclass(frozen=True)
class Pi0FastConfig:
    """Everything the policy needs beyond the weights."""

    paligemma: PaliGemmaConfig
    layout: str  # "lerobot", "paligemma" or "openpi": how the weights are named
    prompt_format: str = "openpi"
    relaxed_decoding: bool = False  # FAST decode pads/truncates instead of returning zeros (LeRobot)
    validate_action_prefix: bool = False  # LeRobot: a generation not starting with "Action:" decodes to zeros
    chunk_size: int = 10
    action_dim: int = 7
    state_dim: int = 8
    tokenizer_max_length: int = 48
    max_decoding_steps: int = 256
    fast_skip_tokens: int = 128
    image_size: int = 224
    normalization: dict[str, str] = field(default_factory=lambda: {"STATE": "IDENTITY", "ACTION": "IDENTITY"})
    text_tokenizer: str = "google/paligemma-3b-pt-224"
    action_tokenizer: str = "physical-intelligence/fast"
    dtype: str = "float32"
    decode_position_gap: int = 0  # openpi's sample_actions: decode step k at position prefix_len + 1 + k (gap 1)
    padding_cameras: int = 0  # black frames after the camera, attended (openpi π0-FAST; LeRobot masks its own out)
    image_resize: str = "area"  # "area": OpenCV area filter to a square (SIMPLER wrappers); "pad": openpi's resize_with_pad

    def __post_init__(self):
        if self.prompt_format not in PROMPT_FORMATS:
            raise ValueError(f"unknown prompt_format {self.prompt_format!r}; choose from {', '.join(PROMPT_FORMATS)}")
        if self.image_resize not in IMAGE_RESIZES:
            raise ValueError(f"unknown image_resize {self.image_resize!r}; choose from {', '.join(IMAGE_RESIZES)}")
        if self.decode_position_gap < 0 or self.padding_cameras < 0:
            raise ValueError("decode_position_gap and padding_cameras must be >= 0")
        for kind, mode in self.normalization.items():
            if mode not in NORMALIZATION_MODES:
                raise ValueError(f"unknown {kind} normalisation {mode!r}; choose from {', '.join(NORMALIZATION_MODES)}")
        for name in ("chunk_size", "action_dim", "state_dim", "tokenizer_max_length", "max_decoding_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def vocab_size(self) -> int:
        return self.paligemma.text_config.vocab_size

    def with_overrides(self, **overrides) -> Pi0FastConfig:
        unknown = sorted(set(overrides) - set(self.__dataclass_fields__) - {"paligemma", "layout"})
        if unknown:
            raise ValueError(f"unknown π0-FAST setting(s) {', '.join(unknown)}; valid: "
                             f"{', '.join(sorted(set(self.__dataclass_fields__) - {'paligemma', 'layout'}))}")
        return replace(self, **overrides)


def paligemma_config(text: TextArchitecture, vision: VisionArchitecture, vocab_size: int = PALIGEMMA_VOCAB
                     ) -> PaliGemmaConfig:
    """The transformers config LeRobot builds for π0-FAST, at the given sizes.

    ``use_bidirectional_attention`` documents intent only: the prefix is attended bidirectionally because the port
    passes ``is_causal=False`` to the attention kernels itself.
    """
    text_config = GemmaConfig(
        vocab_size=vocab_size, hidden_size=text.width, intermediate_size=text.mlp_dim, num_hidden_layers=text.depth,
        num_attention_heads=text.num_heads, num_key_value_heads=text.num_kv_heads, head_dim=text.head_dim,
        hidden_act="gelu_pytorch_tanh", rms_norm_eps=1e-6, max_position_embeddings=8192,
        use_bidirectional_attention=True,
    )
    vision_config = SiglipVisionConfig(
        hidden_size=vision.hidden_size, intermediate_size=vision.intermediate_size,
        num_hidden_layers=vision.num_layers, num_attention_heads=vision.num_heads, patch_size=vision.patch_size,
        image_size=vision.image_size, projection_dim=text.width, vision_use_head=False, layer_norm_eps=1e-6,
        hidden_act="gelu_pytorch_tanh",
    )
    return PaliGemmaConfig(text_config=text_config, vision_config=vision_config, image_token_index=vocab_size,
                           vocab_size=vocab_size, projection_dim=text.width)


def read_config(folder: Path, weight_shapes: dict[str, tuple[int, ...]]) -> Pi0FastConfig:
    """Reads ``folder/config.json``; ``weight_shapes`` (transformers PaliGemma key → shape) settle the
    architecture of LeRobot checkpoints."""
    path = folder / "config.json"
    raw = check_config_kind(path)
    try:
        if raw.get("type") == "pi0_fast":
            return _lerobot_config(folder, raw, weight_shapes)
        return _paligemma_layout_config(folder, raw)
    except Pi0FastConfigError as error:
        raise Pi0FastConfigError(f"{path}: {error}") from None
    except (KeyError, TypeError, ValueError) as error:
        raise Pi0FastConfigError(f"{path}: unusable π0-FAST config ({type(error).__name__}: {error})") from None


def check_config_kind(path: Path) -> dict:
    """The parsed ``config.json``, if it is a LeRobot pi0_fast or a PaliGemma config (read before any weight)."""
    raw = read_json_object(path, "a π0-FAST config.json")
    if raw.get("type") == "pi0_fast" or raw.get("model_type") == "paligemma":
        return raw
    hint = "; it is a SpatialVLA checkpoint: use --policy spatialvla" if raw.get("model_type") == "spatialvla" else ""
    raise Pi0FastConfigError(f"{path} is neither a LeRobot pi0_fast config (\"type\": \"pi0_fast\") nor a PaliGemma "
                             f"config (\"model_type\": \"paligemma\"); found type={raw.get('type')!r}, "
                             f"model_type={raw.get('model_type')!r}{hint}")


def _lerobot_config(folder: Path, raw: dict, shapes: dict[str, tuple[int, ...]]) -> Pi0FastConfig:
    text = _match_text(raw.get("paligemma_variant", "gemma_2b"), shapes)
    vision = _match_vision(shapes)
    vocab = _shape(shapes, "lm_head.weight", "model.language_model.embed_tokens.weight")[0]
    features = raw.get("input_features", {})
    if not any(v.get("type") == "VISUAL" for v in features.values()):
        raise Pi0FastConfigError(f"{folder / 'config.json'} declares no VISUAL input feature")
    state = features.get("observation.state", {}).get("shape", [raw.get("max_state_dim", 32)])
    action = raw.get("output_features", {}).get("action", {}).get("shape", [raw.get("max_action_dim", 32)])
    resolution = raw.get("image_resolution", [224, 224])
    if resolution[0] != resolution[1]:
        raise Pi0FastConfigError(f"only square image resolutions are supported, config asks for {resolution}")
    return Pi0FastConfig(
        paligemma=paligemma_config(text, vision, vocab), layout="lerobot", prompt_format="lerobot",
        relaxed_decoding=True, validate_action_prefix=bool(raw.get("validate_action_token_prefix", True)),
        chunk_size=int(raw.get("chunk_size", 50)), action_dim=int(action[0]), state_dim=int(state[0]),
        tokenizer_max_length=int(raw.get("tokenizer_max_length", 200)),
        max_decoding_steps=int(raw.get("max_decoding_steps", 256)),
        fast_skip_tokens=int(raw.get("fast_skip_tokens", 128)), image_size=int(resolution[0]),
        normalization={k: raw.get("normalization_mapping", {}).get(k, "IDENTITY") for k in ("STATE", "ACTION")},
        text_tokenizer=raw.get("text_tokenizer_name", "google/paligemma-3b-pt-224"),
        action_tokenizer=raw.get("action_tokenizer_name", "physical-intelligence/fast"),
        dtype=raw.get("dtype", "float32"),
    )


def _paligemma_layout_config(folder: Path, raw: dict) -> Pi0FastConfig:
    config = PaliGemmaConfig.from_dict(raw)
    fast_folder = folder / "fast_tokenizer"
    return Pi0FastConfig(
        paligemma=config, layout="paligemma", image_size=config.vision_config.image_size,
        text_tokenizer=str(folder) if (folder / "tokenizer.json").is_file() else "google/paligemma-3b-pt-224",
        action_tokenizer="fast_tokenizer" if fast_folder.is_dir() else "physical-intelligence/fast",
        dtype=str(raw.get("torch_dtype") or raw.get("dtype") or "float32"),
    )


def _shape(shapes: dict[str, tuple[int, ...]], *keys: str) -> tuple[int, ...]:
    for key in keys:
        if key in shapes:
            return shapes[key]
    raise Pi0FastConfigError(f"the checkpoint has none of the weights {', '.join(keys)}")


def _count_layers(shapes: dict[str, tuple[int, ...]], prefix: str) -> int:
    indices = {int(k[len(prefix):].split(".", 1)[0]) for k in shapes if k.startswith(prefix)}
    return max(indices) + 1 if indices else 0


def _match_text(variant: str, shapes: dict[str, tuple[int, ...]]) -> TextArchitecture:
    layer = "model.language_model.layers.0."
    found = (
        _shape(shapes, "lm_head.weight", "model.language_model.embed_tokens.weight")[1],
        _count_layers(shapes, "model.language_model.layers."),
        _shape(shapes, layer + "mlp.gate_proj.weight")[0],
        _shape(shapes, layer + "self_attn.q_proj.weight")[0],
        _shape(shapes, layer + "self_attn.k_proj.weight")[0],
    )
    return _match("Gemma", variant, TEXT_VARIANTS, found, "(width, depth, mlp, query rows, key rows)")


def _match_vision(shapes: dict[str, tuple[int, ...]]) -> VisionArchitecture:
    embeddings = "model.vision_tower.vision_model.embeddings."
    patch = _shape(shapes, embeddings + "patch_embedding.weight")
    positions = _shape(shapes, embeddings + "position_embedding.weight")[0]
    found = (
        patch[0],
        _count_layers(shapes, "model.vision_tower.vision_model.encoder.layers."),
        _shape(shapes, "model.vision_tower.vision_model.encoder.layers.0.mlp.fc1.weight")[0],
        patch[2],
        round(positions**0.5) * patch[2],
    )
    return _match("SigLIP", "siglip_so400m", VISION_VARIANTS, found, "(hidden, layers, mlp, patch, image size)")


def _match(kind: str, named: str, variants: dict, found: tuple[int, ...], legend: str):
    if named in variants and variants[named].signature() == found:
        return variants[named]
    for name, architecture in variants.items():
        if architecture.signature() == found:
            logger.warning("%s: the config names %r, but the weights have the %r sizes %s; using %r (LeRobot "
                           "hard-codes variant sizes, so the weights are the only record of them)",
                           kind, named, name, found, name)
            return architecture
    known = "; ".join(f"{name} {a.signature()}" for name, a in variants.items())
    raise Pi0FastConfigError(f"the checkpoint's {kind} weights have sizes {found} {legend}, which match no known variant "
                     f"({known}); head counts cannot be read from weights, so the architecture is unknown")
