"""Finding a checkpoint folder (a local path, or a Hugging Face Hub id for users who are online) and its dtype."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

WEIGHT_FILES = ("*.json", "*.safetensors", "*.model", "**/*.json", "**/*.safetensors")
"""What a snapshot download fetches: configs, tokenizers and safetensors weights; never pickles or code."""


DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


class CheckpointError(ValueError):
    """A checkpoint that cannot be used as given; the message names the file and what was expected."""


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """The checkpoint is neither a local folder nor reachable on the Hub."""


def resolve_checkpoint(checkpoint: str | Path, allow_patterns: Sequence[str] = WEIGHT_FILES) -> Path:
    """Returns a local folder for ``checkpoint``, downloading a Hub snapshot (safetensors and json only) if needed."""
    path = Path(checkpoint).expanduser()
    if path.exists():
        if not path.is_dir():
            raise CheckpointNotFoundError(f"checkpoint {str(path)!r} is a file; pass the checkpoint folder")
        return path
    name = str(checkpoint)
    if name.count("/") != 1 or name.startswith((".", "/", "~")):
        raise CheckpointNotFoundError(f"checkpoint folder {name!r} does not exist")
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError

    try:
        return Path(snapshot_download(name, allow_patterns=list(allow_patterns)))
    except (OSError, HfHubHTTPError) as error:
        raise CheckpointNotFoundError(
            f"checkpoint {name!r} is not a local folder and could not be fetched from the Hugging Face Hub "
            f"({type(error).__name__}: {str(error).splitlines()[0]}). Download it on a machine that is online and "
            f"pass the folder (--checkpoint /path/to/folder), or use --checkpoint tiny for the untrained tiny model."
        ) from error


def resolve_dtype(dtype: torch.dtype | str | None, default: torch.dtype | str = "float32") -> torch.dtype:
    """A torch dtype from a dtype or its name (``"bfloat16"``, ``"torch.bfloat16"``); None → ``default``."""
    value = default if dtype is None else dtype
    if isinstance(value, torch.dtype) and value in DTYPES.values():
        return value
    if isinstance(value, str) and value.removeprefix("torch.") in DTYPES:
        return DTYPES[value.removeprefix("torch.")]
    raise ValueError(f"unknown dtype {dtype!r}; choose from {', '.join(DTYPES)}")
