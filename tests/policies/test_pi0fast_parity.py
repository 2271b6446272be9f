"""The port against LeRobot 0.6.1's PI0FastPolicy on the tiny checkpoint of fixture A (loaded unchanged)."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file, save_file

from policies.pi0fast import load
from policies.pi0fast.modeling import WeightLoadError
from policies.pi0fast.policy import Pi0FastPolicy
from simpler_scale.core.methods import one_episode
from simpler_scale.core.types import Observation
from tests.conftest import shared_path

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def folder():
    return shared_path("fixtures", "pi0fast-tiny-a", "model")


@pytest.fixture(scope="module")
def reference(folder) -> dict:
    return json.loads((folder / "model_reference.json").read_text())


@pytest.fixture(scope="module")
def arrays(folder) -> dict:
    return dict(np.load(folder / "model_reference.npz"))


@pytest.fixture(scope="module")
def policy(folder) -> Pi0FastPolicy:
    return load(str(folder))


@pytest.fixture(scope="module", params=[0, 1], ids=["input0", "input1"])
def case(request, folder, reference, arrays):
    k = request.param
    inputs = reference["inputs"][k]
    image = np.array(Image.open(folder / inputs["image_png"]).convert("RGB"))
    np.testing.assert_array_equal(image, arrays[f"input{k}_image"])
    return k, inputs, Observation(image, inputs["task"], np.zeros(7), 1.0, np.array(inputs["state_raw"], np.float32))


def test_config_is_honoured(policy, reference):
    config = policy.config
    assert config.layout == "lerobot" and config.prompt_format == "lerobot" and config.relaxed_decoding
    assert (config.tokenizer_max_length, config.max_decoding_steps, config.chunk_size) == (48, 12, 5)
    assert config.normalization == {"STATE": "MEAN_STD", "ACTION": "MEAN_STD"}
    assert config.validate_action_prefix is False
    text = policy.model.paligemma.config.text_config
    for name in ("hidden_size", "num_hidden_layers", "intermediate_size", "num_attention_heads",
                 "num_key_value_heads", "head_dim", "vocab_size"):
        assert getattr(text, name) == reference["hf_text_config"][name], name
    vision = policy.model.paligemma.config.vision_config
    for name in ("hidden_size", "num_hidden_layers", "intermediate_size", "num_attention_heads", "patch_size"):
        assert getattr(vision, name) == reference["hf_vision_config"][name], name
    assert policy.text.action_prefix_ids == reference["action_prefix_ids"]
    assert (policy.text.end_id, policy.text.bos_id, policy.text.eos_id) == (
        reference["bar_id"], reference["bos_id"], reference["eos_id"])
    low, high = reference["boosted_pg_id_range"]  # the trained FAST ids, in PaliGemma ids
    assert (policy.fast_slice.start, policy.fast_slice.stop) == (low, high + 1)


def test_inputs_match(policy, case, arrays):
    k, inputs, observation = case
    prepared = policy.prepare(observation)
    np.testing.assert_allclose(prepared.state_normalized, inputs["state_normalized"], rtol=0, atol=1e-6)
    assert prepared.prompt == inputs["prompt_text"]
    assert prepared.prompt_ids == inputs["prompt_ids_padded"]
    assert prepared.prompt_mask == [bool(m) for m in inputs["prompt_attention_mask"]]
    np.testing.assert_allclose(prepared.pixels.numpy(), arrays[f"input{k}_pixel_values"], rtol=0, atol=1e-7)


def test_greedy_ids_with_kv_cache(policy, case):
    _, inputs, observation = case
    prediction = policy.predict_chunks([observation])
    assert prediction.ids[0] == inputs["generated_pg_ids"] == inputs["generated_pg_ids_no_kv_cache"]
    assert [t.position for t in prediction.traces[0].tokens] == list(range(len(inputs["generated_pg_ids"])))


def test_logits_teacher_forced(policy, case, arrays):
    """Each step's full-vocabulary logits, with the reference's tokens fed back (so a near-tie cannot diverge)."""
    k, inputs, observation = case
    rows = []

    def choose(position, logits, vocab):
        rows.append(logits.double().numpy())
        return inputs["generated_pg_ids"][len(rows) - 1]

    policy.token_loop([observation])(one_episode(choose))
    logits = np.stack(rows)
    np.testing.assert_allclose(logits[:, 256000:257152], arrays[f"input{k}_logits_256000_257152"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(logits[:, :512], arrays[f"input{k}_logits_0_512"], rtol=0, atol=1e-5)
    logsumexp = np.log(np.exp(logits - logits.max(1, keepdims=True)).sum(1)) + logits.max(1)
    np.testing.assert_allclose(logsumexp, arrays[f"input{k}_logsumexp"], rtol=0, atol=1e-5)
    assert logits.argmax(1).tolist() == inputs["argmax_check"]


def test_actions_before_and_after_unnormalisation(policy, case):
    _, inputs, observation = case
    prediction = policy.predict_chunks([observation])
    chunk = prediction.chunks[0]
    np.testing.assert_allclose(policy.decode_actions(prediction.ids[0]), inputs["actions_normalized"], rtol=0,
                               atol=1e-6)
    np.testing.assert_allclose(chunk, inputs["actions_unnormalized"], rtol=0, atol=1e-6)
    assert chunk.shape == (5, 7)


def test_detokenize_vectors_with_the_prefix_check_on(policy, reference, caplog):
    checked = Pi0FastPolicy(policy.model, dataclasses.replace(policy.config, validate_action_prefix=True),
                            policy.text, policy.fast, policy.normalizer, checkpoint=policy.checkpoint)
    for vector in reference["detokenize_vectors"]:
        fast_ids = checked.fast_ids(vector["pg_ids"])
        assert [i for i in fast_ids if 0 <= i < checked.fast.bpe_vocab_size] == vector["fast_ids"], vector["name"]
        np.testing.assert_allclose(checked.decode_actions(vector["pg_ids"]), vector["actions"], rtol=0, atol=1e-6)
    # "no_end_marker": EOS and pads stay in the sequence; their FAST ids do not exist and are dropped, counted.
    assert checked.fast.counts.dropped_ids >= 3
    without_prefix = reference["detokenize_vectors"][0]["pg_ids"][3:]
    with caplog.at_level(logging.WARNING, logger="policies.pi0fast.policy"):
        np.testing.assert_array_equal(checked.decode_actions(without_prefix), np.zeros((5, 7)))
    assert checked.try_decode_actions(without_prefix) is None and "no 'Action:' part" in caplog.text


def test_plain_paligemma_layout_loads_through_the_key_map(tmp_path, folder, policy, reference, case):
    """The same weights under transformers-4.x PaliGemma names, without the (tied) LM head, with a HF config."""
    _, inputs, observation = case
    renamed = {}
    for key, tensor in load_file(folder / "model.safetensors").items():
        key = key.removeprefix("model.paligemma_with_expert.paligemma.")
        if key == "lm_head.weight":
            continue
        key = key.replace("model.language_model.", "language_model.model.").removeprefix("model.")
        renamed[key] = tensor
    plain = tmp_path / "plain"
    plain.mkdir()
    save_file(renamed, plain / "model.safetensors")
    (plain / "config.json").write_text(json.dumps(policy.model.paligemma.config.to_dict()))
    for name in ("policy_preprocessor.json", "policy_postprocessor.json",
                 "policy_preprocessor_step_3_normalizer_processor.safetensors",
                 "policy_postprocessor_step_0_unnormalizer_processor.safetensors", "fast_tokenizer"):
        (plain / name).symlink_to(folder / name)
    (plain / "tokenizer.json").symlink_to(folder / "text_tokenizer" / "tokenizer.json")
    ported = load(str(plain), prompt_format="lerobot", relaxed_decoding=True, chunk_size=5, max_decoding_steps=12,
                  state_dim=8)
    assert ported.config.layout == "paligemma"
    prediction = ported.predict_chunks([observation])
    np.testing.assert_allclose(prediction.chunks[0], inputs["actions_unnormalized"], rtol=0, atol=1e-6)
    assert prediction.ids[0] == inputs["generated_pg_ids"]


@pytest.mark.parametrize("edit, message", [
    ("drop", "1 missing: model.language_model.norm.weight"),
    ("add", "unexpected tensor"),
    ("reshape", "mismatched shapes: model.language_model.norm.weight: checkpoint (31,) vs model (32,)"),
])
def test_weight_problems_are_errors_naming_them(tmp_path, folder, edit, message):
    tensors = load_file(folder / "model.safetensors")
    key = "model.paligemma_with_expert.paligemma.model.language_model.norm.weight"
    if edit == "drop":
        del tensors[key]
    elif edit == "add":
        tensors["model.paligemma_with_expert.gemma_expert.extra.weight"] = torch.zeros(2)
    else:
        tensors[key] = tensors[key][:31].clone()
    broken = tmp_path / edit
    broken.mkdir()
    for item in folder.iterdir():
        if item.name != "model.safetensors":
            (broken / item.name).symlink_to(item)
    save_file(tensors, broken / "model.safetensors")
    with pytest.raises(WeightLoadError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load(str(broken))
