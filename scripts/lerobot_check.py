"""Does LeRobot 0.6 load what ``simpler_scale.convert openpi`` writes? LeRobot hard-codes PaliGemma-3B's sizes, so the
check needs a full-size conversion; this makes one without a download and loads it with LeRobot (docs/checkpoints.md,
"Checked with LeRobot"). Two steps, two interpreters (LeRobot is not a dependency of this project):

    PYTHONPATH=$PWD .venv/bin/python scripts/lerobot_check.py openpi-tree /tmp/openpi-full   # 5.7 GB, random bf16
    .venv/bin/python -m simpler_scale.convert openpi /tmp/openpi-full /tmp/openpi-full-lerobot
    /tmp/lerobot-venv/bin/python scripts/lerobot_check.py lerobot /tmp/openpi-full-lerobot  # Python >= 3.12

The tree has openpi's leaves at gemma_2b / so400m with random weights, the fixture's Bridge-like statistics, and
beside the step folder the stand-in tokenizers of ``random-full`` (full vocabulary), which the conversion bundles.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FIXTURE_STEP = REPO / "tests" / "fixtures" / "openpi-tiny" / "checkpoint" / "1000"
STEP = "1000"
HEAD = "model.paligemma_with_expert.paligemma.lm_head.weight"


def write_openpi_tree(out: Path, seed: int = 0) -> None:
    """A full-size openpi π0-FAST checkpoint folder with random weights (N(0, 0.02²); SigLIP LayerNorm scales 1)."""
    import ml_dtypes
    import numpy as np

    from policies.pi0fast.configuration import PALIGEMMA_VOCAB, TEXT_VARIANTS, VISION_VARIANTS
    from policies.pi0fast.full import stand_in_fast_tokenizer, stand_in_text_tokenizer
    from policies.pi0fast.openpi import IMG, expected_shapes, write_params

    rng = np.random.default_rng(seed)
    shapes = expected_shapes(TEXT_VARIANTS["gemma_2b"], VISION_VARIANTS["siglip_so400m"], PALIGEMMA_VOCAB)
    leaves = {}
    for name, shape in sorted(shapes.items()):
        unit_scale = name.startswith(IMG) and name.endswith("/scale")  # SigLIP multiplies by the scale itself
        values = np.ones(shape, np.float32) if unit_scale else rng.standard_normal(shape, np.float32) * 0.02
        leaves[name] = values.astype(ml_dtypes.bfloat16)
    write_params(out / STEP, leaves)
    shutil.copytree(FIXTURE_STEP / "assets", out / STEP / "assets")
    (out / "text_tokenizer").mkdir()
    stand_in_text_tokenizer(PALIGEMMA_VOCAB).tokenizer.save(str(out / "text_tokenizer" / "tokenizer.json"))
    stand_in_fast_tokenizer(seed).save_pretrained(out / "fast_tokenizer")


def check_with_lerobot(folder: Path, decoding_steps: int = 8) -> None:
    """``PI0FastPolicy.from_pretrained``, the saved pipelines (``make_pre_post_processors``), and one action chunk
    on a dummy batch.

    The published FAST processor is Hub remote code (``trust_remote_code``), which cannot be fetched offline and is
    not ours to ship; LeRobot's policy reads only its ``bpe_tokenizer``, ``min_token`` and ``scale``, so those come
    from the folder's ``fast_tokenizer/`` files instead of the remote class."""
    import types

    import lerobot
    import torch
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.pi0_fast import modeling_pi0_fast
    from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPolicy
    from lerobot.processor import tokenizer_processor
    from safetensors.torch import load_file
    from transformers import AutoTokenizer

    folder = folder.resolve()
    real_from_pretrained = modeling_pi0_fast.AutoProcessor.from_pretrained

    def fast_processor(name, **kwargs):
        path = folder / name
        if not (path / "processor_config.json").is_file():
            return real_from_pretrained(name, **kwargs)
        config = json.loads((path / "processor_config.json").read_text())
        return types.SimpleNamespace(bpe_tokenizer=AutoTokenizer.from_pretrained(path / "bpe_tokenizer"),
                                     min_token=config["min_token"], scale=config["scale"])

    for module in (modeling_pi0_fast, tokenizer_processor):
        module.AutoProcessor = types.SimpleNamespace(from_pretrained=fast_processor)
    print(f"lerobot {lerobot.__version__}, torch {torch.__version__}")
    started = time.perf_counter()
    os.chdir(folder)  # the folder's own tokenizers are named by sub-folder, which transformers resolves from here
    policy = PI0FastPolicy.from_pretrained(folder)
    print(f"PI0FastPolicy.from_pretrained: {time.perf_counter() - started:.1f} s")
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(folder))
    print("pre:", [type(step).__name__ for step in pre.steps])
    print("post:", [type(step).__name__ for step in post.steps])

    # from_pretrained prints and swallows a failed load_state_dict, so compare every stored tensor to the model's.
    parameters = policy.state_dict()
    stored = load_file(folder / "model.safetensors")
    differing = [key for key, value in stored.items()
                 if not torch.equal(parameters[key], value.to(parameters[key].dtype))]
    head = parameters["model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"]
    print(f"{len(stored)} stored tensors, {len(differing)} differ from the loaded model {differing[:3]}; "
          f"embedding == stored head: {torch.equal(head, stored[HEAD].to(head.dtype))}; "
          f"dtypes: {sorted({str(value.dtype) for value in parameters.values()})}")
    del stored

    side = policy.config.image_resolution[0]
    observation = {"observation.images.base_0_rgb": torch.rand(3, side, side),
                   "observation.state": torch.rand(policy.config.input_features["observation.state"].shape[0]),
                   "task": "put the spoon on the towel"}
    batch = pre(observation)
    print("preprocessed:", {key: tuple(value.shape) for key, value in batch.items() if torch.is_tensor(value)})
    policy.config.max_decoding_steps = decoding_steps
    started = time.perf_counter()
    chunk = policy.predict_action_chunk(batch)
    print(f"predict_action_chunk ({decoding_steps} decoding steps): {time.perf_counter() - started:.1f} s, "
          f"shape {tuple(chunk.shape)}, finite {bool(torch.isfinite(chunk).all())}")
    actions = post(chunk)
    print("postprocessed:", tuple(actions.shape), actions[0, 0].tolist())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("step", choices=["openpi-tree", "lerobot"])
    parser.add_argument("folder", type=Path)
    args = parser.parse_args(argv)
    if args.step == "openpi-tree":
        sys.path.insert(0, str(REPO))
        write_openpi_tree(args.folder)
    else:
        check_with_lerobot(args.folder)
    return 0


if __name__ == "__main__":
    sys.exit(main())
