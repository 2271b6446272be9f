"""The policy I/O of openpi training configs, by name: what an openpi checkpoint does not record itself.

An openpi checkpoint holds the weights (``params/``) and the normalisation statistics (``assets/<id>/``) but not the
``TrainConfig`` it was trained with; its data transforms (prompt, state layout, cameras, action horizon, FAST
tokenizer) live in openpi's ``training/config.py``. The public Bridge fine-tunes (e.g.
``HaomingSong/openpi0-fast-bridge-fft``, config ``pi0_fast_bridge_fft_pt_tokenizer``) were trained from configs
that are not public, so the ``bridge`` preset is what their public traces fix, each field with its source;
references are openpi @ 15a9616 unless a fork is named (``DelinQu/SimplerEnv-OpenVLA`` @ ccfe380, the SimplerEnv
client those checkpoints were evaluated with; ``HaomingSong/openpi`` branch ``bridge`` @ bdb9e25).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from policies.checkpoints import CheckpointError

DEFAULT_PRESET = "bridge"


class UnknownPresetError(CheckpointError):
    """A preset name that is not in :data:`PRESETS`."""


@dataclass(frozen=True)
class OpenpiPreset:
    """The ``Pi0FastConfig`` policy fields of one openpi training config (architecture comes from the weights)."""

    chunk_size: int
    action_dim: int
    state_dim: int
    tokenizer_max_length: int
    max_decoding_steps: int
    padding_cameras: int
    image_resize: str
    action_tokenizer: str
    text_tokenizer: str = "google/paligemma-3b-pt-224"
    asset_id: str | None = None  # None: the checkpoint's only assets/<id>/ folder

    def config_fields(self) -> dict:
        """The fields every openpi checkpoint shares (openpi's own code), then this preset's."""
        fields = asdict(self)
        fields.pop("asset_id")
        return {**OPENPI_BEHAVIOUR, **fields}


OPENPI_BEHAVIOUR = {
    "layout": "openpi",
    "prompt_format": "openpi",  # tokenizer.py:64-75: "Task: {lower-cased}, State: {bins};\n", no postfix at inference
    "relaxed_decoding": False,  # tokenizer.py:119-134 + the FAST processor: a wrong coefficient count gives zeros
    "validate_action_prefix": False,  # extract_actions looks for "Action: " anywhere in the text
    "decode_position_gap": 1,  # pi0_fast.py:293: decode step k runs at position prefill_len + 1 + k
    "fast_skip_tokens": 128,  # tokenizer.py:136-139: pg = vocab - 1 - 128 - fast
    "normalization": {"STATE": "QUANTILES", "ACTION": "QUANTILES"},  # config.py:187 (quantiles unless PI0)
}
"""openpi behaviour for π0-FAST whatever the training config (its code, not its settings)."""

PRESETS = {
    "bridge": OpenpiPreset(
        chunk_size=5,  # the paper's chunk 5; SimplerEnv client pi0_or_fast.py:22-23,176 takes actions[:5]
        action_dim=7,  # LiberoOutputs keeps the first 7 dims; fork Pi0FASTConfig(action_dim=7) (inferred for the FAST decode)
        state_dim=8,  # client pi0_or_fast.py:94-111: [xyz, rpy, 0 pad, gripper openness]
        tokenizer_max_length=180,  # fork training/config.py: Pi0FASTConfig(max_token_len=180)
        max_decoding_steps=256,  # pi0_fast.py:241 default (no sample_kwargs in the configs)
        padding_cameras=2,  # Pi0FAST's 3 image slots, one camera sent (client :170-176); pi0-FAST attends the
        # black padding frames (libero_policy.py: mask np.True_ if PI0_FAST)
        image_resize="area",  # client pi0_or_fast.py:234-236 cv2 INTER_AREA to 224 (server's resize_with_pad: no-op)
        action_tokenizer="physical-intelligence/fast",  # "pt_tokenizer" = the pretrained universal FAST (inferred
        # from the config name; tokenizer.py:61 default)
    ),
}
"""Known openpi training configs' policy I/O; ``bridge`` is the default, for the public Bridge fine-tunes."""


def preset(name: str | None) -> OpenpiPreset:
    """The preset ``name`` (None: :data:`DEFAULT_PRESET`); an unknown name raises :class:`UnknownPresetError`."""
    name = DEFAULT_PRESET if name is None else name
    if name not in PRESETS:
        raise UnknownPresetError(f"unknown openpi preset {name!r}; known: {', '.join(PRESETS)} (the policy I/O of an "
                                 f"openpi checkpoint cannot be read from it; add its training config to "
                                 f"policies/pi0fast/presets.py)")
    return PRESETS[name]
