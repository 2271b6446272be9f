"""``write_checkpoint``: a SpatialVLA model as a folder in the official checkpoint layout, which ``load`` reads back.

config.json, model.safetensors (the original's tensor names, ``KEY_MAP`` reversed, and the action rows of the
embedding table as ``spatial_embed_tokens.weight``), tokenizer.json, processor_config.json, preprocessor_config.json.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import save_file
from tokenizers import Tokenizer

from policies.spatialvla.modeling import SPATIAL_EMBEDDINGS, SpatialVLAModel, checkpoint_name

WEIGHTS = "model.safetensors"


def checkpoint_tensors(model: SpatialVLAModel) -> dict[str, torch.Tensor]:
    """Every parameter under its checkpoint name, contiguous on the CPU (the loader's inverse)."""
    tensors = {checkpoint_name(name): tensor.detach().to("cpu").contiguous()
               for name, tensor in model.state_dict().items()}
    embeddings = tensors["language_model.model.embed_tokens.weight"]
    tensors[SPATIAL_EMBEDDINGS] = embeddings[-model.config.spatial_token_num:].clone()
    return tensors


def write_checkpoint(folder: Path, model: SpatialVLAModel, config: dict, processor_config: dict, image_config: dict,
                     tokenizer: Tokenizer) -> Path:
    """Writes the folder (its files replaced whole; call on a fresh or a training-owned folder)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    dtype = str(model.dtype).removeprefix("torch.")
    files = {"config.json": {**config, "torch_dtype": dtype}, "processor_config.json": processor_config,
             "preprocessor_config.json": image_config}
    for name, value in files.items():
        (folder / name).write_text(json.dumps(value, indent=1) + "\n")
    (folder / "tokenizer.json").write_text(tokenizer.to_str())
    save_file(checkpoint_tensors(model), str(folder / WEIGHTS), metadata={"format": "pt"})
    return folder
