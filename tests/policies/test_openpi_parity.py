"""The openpi π0-FAST port against openpi's own outputs on the tiny fixture ``tests/fixtures/openpi-tiny`` (made by
running openpi @ 15a9616; see its README): direct load of the orbax checkpoint and the converted LeRobot folder."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from policies.pi0fast import load
from policies.pi0fast.conversion import convert_openpi
from policies.pi0fast.policy import Pi0FastPolicy
from policies.pi0fast.processing import image_pixels
from simpler_scale.core.types import Observation

FIXTURE = Path(__file__).parents[1] / "fixtures" / "openpi-tiny"
CHECKPOINT = FIXTURE / "checkpoint"
LOGIT_TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def reference() -> dict:
    return json.loads((FIXTURE / "reference.json").read_text())


@pytest.fixture(scope="module")
def arrays() -> dict:
    return load_file(str(FIXTURE / "reference.safetensors"))


@pytest.fixture(scope="module")
def direct() -> Pi0FastPolicy:
    pytest.importorskip("tensorstore")
    return load(str(CHECKPOINT))


@pytest.fixture(scope="module")
def converted(tmp_path_factory) -> Pi0FastPolicy:
    pytest.importorskip("tensorstore")
    out = convert_openpi(str(CHECKPOINT), tmp_path_factory.mktemp("converted") / "pi0fast")
    return load(str(out))


@pytest.fixture(params=["direct", "converted"])
def policy(request) -> Pi0FastPolicy:
    return request.getfixturevalue(request.param)


def observation(reference: dict, arrays: dict, index: int, image: str = "image_224_uint8") -> Observation:
    inputs = reference["inputs"][index]
    return Observation(arrays[f"obs{index}_{image}"], inputs["prompt_raw"], np.zeros(7), 1.0,
                       np.array(inputs["state_raw"], np.float32))


def run(policy: Pi0FastPolicy, obs: Observation, forced: list[int] | None = None) -> tuple[list[int], torch.Tensor]:
    """The generated ids and each step's logits; ``forced`` feeds those ids instead of the argmax."""
    rows: list[torch.Tensor] = []

    def choose(positions, logits, vocabs, samples, greedy_ids=None):
        rows.append(logits[0].clone())
        return [forced[len(rows) - 1] if forced is not None else int(logits[0].argmax())]

    steps = policy.config.max_decoding_steps
    if forced is not None:
        policy.config = policy.config.with_overrides(max_decoding_steps=len(forced))
    try:
        ids = policy.token_loop([obs])(choose)[0]
    finally:
        policy.config = policy.config.with_overrides(max_decoding_steps=steps)
    return ids, torch.stack(rows)


def test_the_preset_and_the_architecture_come_from_the_checkpoint(direct, reference):
    config, text = direct.config, direct.model.paligemma.config.text_config
    gemma = reference["model"]["gemma"]
    assert (text.hidden_size, text.num_hidden_layers, text.num_attention_heads, text.num_key_value_heads,
            text.head_dim, text.intermediate_size, text.vocab_size) == (
        gemma["width"], gemma["depth"], gemma["num_heads"], gemma["num_kv_heads"], gemma["head_dim"],
        gemma["mlp_dim"], gemma["vocab_size"])
    assert direct.model.paligemma.config.vision_config.num_hidden_layers == reference["model"]["siglip"]["depth"]
    assert (config.chunk_size, config.action_dim, config.padding_cameras, config.decode_position_gap) == (5, 7, 2, 1)
    assert config.prompt_format == "openpi" and not config.relaxed_decoding
    assert direct.normalizer.convention == "openpi" and direct.normalizer.eps == 1e-6


@pytest.mark.parametrize("index", [0, 1, 2])
def test_prompt_state_and_greedy_decoding_match_openpi(policy, reference, arrays, index):
    inputs = reference["inputs"][index]
    obs = observation(reference, arrays, index)
    prepared = policy.prepare(obs)
    np.testing.assert_array_equal(prepared.state_normalized, inputs["state_normalized"])
    assert policy._prefix_ids(prepared) == inputs["prompt_tokens"]
    ids, logits = run(policy, obs)
    assert ids == inputs["generated_pg_ids"]
    expected = torch.from_numpy(arrays[f"obs{index}_greedy_logits_first16"])
    torch.testing.assert_close(logits[:16], expected, atol=LOGIT_TOLERANCE, rtol=0)
    torch.testing.assert_close(torch.logsumexp(logits, -1), torch.from_numpy(arrays[f"obs{index}_greedy_logsumexp"]),
                               atol=LOGIT_TOLERANCE, rtol=0)


@pytest.mark.parametrize("index", [0, 1, 2])
@pytest.mark.parametrize("name", ["action_fast_chunk", "random_ids", "text_then_loc"])
def test_forced_continuations_match_openpi_logits(policy, reference, arrays, index, name):
    ids = reference["forced_sequences"][name]["ids"]
    _, logits = run(policy, observation(reference, arrays, index), forced=ids)
    expected = torch.from_numpy(arrays[f"obs{index}_forced_{name}_logits"])
    torch.testing.assert_close(logits[: len(expected)], expected[: len(logits)], atol=LOGIT_TOLERANCE, rtol=0)
    assert logits.argmax(-1).tolist()[: len(expected)] == reference["inputs"][index]["forced"][name][
        "argmax_per_step"][: len(logits)]


@pytest.mark.parametrize("index", [0, 1, 2])
def test_actions_match_openpi_exactly(policy, reference, arrays, index):
    inputs = reference["inputs"][index]
    chunk = policy.unnormalize(policy.decode_actions(inputs["generated_pg_ids"]))
    np.testing.assert_array_equal(chunk, np.array(inputs["actions_final"]))
    forced = reference["forced_sequences"]["action_fast_chunk"]
    normalized = policy.decode_actions(forced["ids"])
    np.testing.assert_array_equal(normalized, np.array(forced["extract_actions"]))
    np.testing.assert_array_equal(policy.unnormalize(normalized), np.array(forced["extract_actions_unnormalized"]))


def test_openpi_resize_with_pad_reproduces_its_224_image(direct, reference, arrays):
    pad = direct.config.with_overrides(image_resize="pad")
    pixels = image_pixels(arrays["obs1_image_raw"], 224, pad.image_resize)
    expected = torch.from_numpy(arrays["obs1_image_224_uint8"] / 255.0).float().permute(2, 0, 1)[None] * 2 - 1
    torch.testing.assert_close(pixels, expected, atol=0, rtol=0)


def test_the_converted_folder_equals_the_direct_load_bit_for_bit(direct, converted):
    ours, theirs = direct.model.paligemma.state_dict(), converted.model.paligemma.state_dict()
    assert ours.keys() == theirs.keys()
    assert all(torch.equal(ours[k], theirs[k]) and ours[k].dtype == theirs[k].dtype for k in ours)
    assert converted.config == direct.config.with_overrides(text_tokenizer="text_tokenizer",
                                                            action_tokenizer="fast_tokenizer", layout="lerobot")
    for key in direct.normalizer.stats:
        for name, value in direct.normalizer.stats[key].items():
            assert torch.equal(value, converted.normalizer.stats[key][name])
    assert (direct.normalizer.modes, direct.normalizer.eps, direct.normalizer.convention) == (
        converted.normalizer.modes, converted.normalizer.eps, converted.normalizer.convention)


def test_the_converted_folder_loads_without_tensorstore(tmp_path):
    pytest.importorskip("tensorstore")
    out = convert_openpi(str(CHECKPOINT), tmp_path / "converted")
    code = ("import sys; sys.modules['tensorstore'] = None\n"
            "from policies.pi0fast import load\n"
            f"policy = load({str(out)!r})\n"
            "assert 'tensorstore' not in sys.modules or sys.modules['tensorstore'] is None\n"
            "print(policy.config.decode_position_gap)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "1"
