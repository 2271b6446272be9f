"""The SpatialVLA adapter on the tiny model (no files needed), its decoding contract, and its bad-input errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file
from scipy.optimize import least_squares

from policies.chunking import ChunkBroker
from policies.spatialvla import load
from policies.spatialvla.configuration import SpatialVLAConfigError
from policies.spatialvla.modeling import SOFTCAPPED_ATTENTION, CheckpointMismatchError
from policies.spatialvla.processing import FACTORS, ROTATION_AXES, TRANSLATION_AXES, gaussian_bin_edges
from policies.spatialvla.tiny import tiny_config_dict, tiny_tokenizer
from simpler_scale.core.attention import AttentionTemperature
from simpler_scale.core.methods import build_method, one_episode
from simpler_scale.core.policy import ChunkPredictor, StepOutput
from simpler_scale.core.types import Observation
from tests.conftest import shared_path

INSTRUCTION = "put the spoon on the towel"


@pytest.fixture(scope="module")
def policy():
    return load("tiny")


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    return np.random.default_rng(7).integers(0, 256, (480, 640, 3), dtype=np.uint8)


def observation(image: np.ndarray) -> Observation:
    return Observation(image, INSTRUCTION, np.zeros(7), 1.0, np.zeros(8))


def chunk(policy, image: np.ndarray) -> np.ndarray:
    """The greedy un-normalised (4, 7) chunk of one image."""
    return policy.predict_chunks([observation(image)]).chunks[0]


def recorded(policy, image, gamma=1.0):
    """(position, vocab slice, logits) of every generated position under greedy choices."""
    calls = []

    def choose(position, logits, vocab):
        calls.append((position, vocab, logits.clone()))
        return int(logits.argmax())

    with AttentionTemperature(policy.vision_attention_modules()).applied(gamma):
        policy.token_loop([observation(image)])(one_episode(choose))
    return calls


def test_tiny_builds_offline_and_acts(policy, image):
    assert isinstance(policy, ChunkPredictor)
    assert (policy.name, policy.checkpoint) == ("spatialvla", "tiny")
    prediction = policy.predict_chunks([observation(image)])
    assert prediction.chunks.shape == (1, 4, 7) and len(prediction.traces[0].tokens) == 12
    assert prediction.ids == [[t.token_id for t in prediction.traces[0].tokens]]
    step = ChunkBroker(policy).act_batch([observation(image)])
    assert isinstance(step, StepOutput) and step.actions.shape == (1, 7) and np.isfinite(step.actions).all()
    assert step.actions[0, 6] in (-1.0, 1.0)
    assert len(step.traces[0].tokens) == 12 and step.decode_failed == [False]


def test_every_generation_decodes(policy, image):
    episodes = ChunkBroker(policy)
    episodes.reset(2)
    for _ in range(2):
        step = episodes.act_batch([observation(image), observation(np.roll(image, 40, axis=1))])
        assert step.decode_failed == [False, False]


def test_one_model_call_per_control_step(policy, image, monkeypatch):
    calls = []
    prefill = policy.model.prefill
    monkeypatch.setattr(policy.model, "prefill", lambda *a: calls.append(1) or prefill(*a))
    episode = ChunkBroker(policy)
    for _ in range(3):
        step = episode.act_batch([observation(image)], [build_method("scale", sampled_positions=3, T0=0.3, alpha=0.8)])
        assert step.traces[0] is not None
    assert len(calls) == 3


def test_reset_starts_a_fresh_ensemble(policy, image):
    episode = ChunkBroker(policy)
    first = episode.act_batch([observation(image)]).actions[0]
    episode.act_batch([observation(np.roll(image, 40, axis=1))])
    episode.reset()
    assert np.array_equal(episode.act_batch([observation(image)]).actions[0], first)


def test_tiny_is_deterministic_and_greedy_repeats(policy, image):
    again = load("tiny")
    for (name, ours), theirs in zip(policy.model.state_dict().items(), again.model.state_dict().values(), strict=True):
        assert torch.equal(ours, theirs), name
    first = chunk(policy, image)
    assert np.array_equal(first, chunk(policy, image))
    assert np.array_equal(first, chunk(again, image))


def test_each_position_offers_its_factor_slice(policy, image):
    config = policy.model.config
    begin = config.action_token_begin_idx
    blocks = {"translation": (begin, begin + 4096), "rotation": (begin + 4096, begin + 8192),
              "gripper": (begin + 8192, begin + 8194)}
    assert blocks["gripper"][1] == config.vocab_size
    calls = recorded(policy, image)
    assert [position for position, _, _ in calls] == list(range(12))
    for position, vocab, logits in calls:
        assert vocab.factor == FACTORS[position % 3]
        assert (vocab.start, vocab.stop) == blocks[vocab.factor]
        assert logits.shape == (config.vocab_size,) and logits.dtype == torch.float32


@pytest.mark.parametrize("method_name, params", [("sampling", {"temperature": 20.0}), ("scale", {"T0": 5.0})])
def test_sampled_positions_never_leave_their_slice(policy, image, method_name, params):
    method = build_method(method_name, sampled_positions=3, **params)
    slices = policy.processor.action_tokenizer.slices
    sampled = []
    for seed in range(4):
        method.reset(seed)
        for token in policy.predict_chunks([observation(image)], [method]).traces[0].tokens:
            assert token.factor == FACTORS[token.position % 3]
            if token.active:
                assert slices[token.position % 3].contains(token.token_id), token
                sampled.append(token.token_id)
            else:
                assert token.tau is None
    assert len(set(sampled)) > 3, "hot sampling should spread over many ids"


def test_greedy_is_unconstrained_then_clipped_per_factor(policy):
    tokenizer = policy.processor.action_tokenizer
    translation, rotation, gripper = tokenizer.slices
    wrong_blocks = np.array([rotation.start, gripper.start, translation.start] * 4)  # each id in another block
    clipped = np.array([translation.stop - 1, rotation.stop - 1, gripper.start] * 4)
    assert np.array_equal(tokenizer.decode(wrong_blocks), tokenizer.decode(clipped))


def test_gamma_changes_siglip_and_gamma_one_is_bit_identical(policy, image):
    pixels = policy.processor.pixel_values(image)
    tower = policy.model.vision_tower
    attention = AttentionTemperature(policy.vision_attention_modules())
    with torch.inference_mode():
        plain = tower(pixels).last_hidden_state
        with attention.applied(1.0):
            same = tower(pixels).last_hidden_state
        with attention.applied(2.0):
            flatter = tower(pixels).last_hidden_state
        after = tower(pixels).last_hidden_state
    assert torch.equal(plain, same) and torch.equal(plain, after)
    assert (plain - flatter).abs().max() > 1e-3


def test_method_gamma_reaches_the_vision_tower(policy, image):
    method = build_method("scale-visual")
    method.controller.gamma = 2.0  # as if the controller had proposed it
    logits_seen = []

    def generate(choose):
        def recording(position, logits, vocab):
            logits_seen.append(logits.clone())
            return choose(position, logits, vocab)

        return policy.token_loop([observation(image)])(one_episode(recording))[0]

    _, trace = method.decode(generate, policy.attention)
    assert trace.gamma == 2.0
    expected = [logits for _, _, logits in recorded(policy, image, gamma=2.0)]
    assert all(torch.equal(a, b) for a, b in zip(logits_seen, expected, strict=True))
    assert not torch.equal(logits_seen[0], recorded(policy, image)[0][2])


def test_tiny_bfloat16(image):
    policy = load("tiny", dtype="bfloat16")
    assert policy.model.dtype == torch.bfloat16
    action = ChunkBroker(policy).act_batch([observation(image)]).actions[0]
    assert np.isfinite(action).all() and action[6] in (-1.0, 1.0)


def test_tiny_bins_follow_the_checkpoints_gaussian_construction():
    """Fit (mu, sigma) to each axis of a real processor's bin_policy: our construction reproduces every edge."""
    processor = json.loads(shared_path("fixtures", "spatialvla-tiny-a", "processor_config.json").read_text())
    for factor, axes in (("translation", TRANSLATION_AXES), ("rotation", ROTATION_AXES)):
        for axis in axes:
            edges = np.asarray(processor["bin_policy"][factor][axis])
            n = len(edges) - 1
            fit = least_squares(lambda p: gaussian_bin_edges(axis, n, p[0], abs(p[1])) - edges,  # noqa: B023
                                x0=[np.median(edges), np.std(edges)])
            assert np.abs(fit.fun).max() < 1e-7, (factor, axis, np.abs(fit.fun).max())


# --- bad input -----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [np.zeros((224, 224, 3), np.uint8), np.zeros((480, 640, 3), np.float32),
                                 np.zeros((480, 640), np.uint8)])
def test_wrong_image_is_rejected(policy, bad):
    with pytest.raises(ValueError, match=r"\(480, 640, 3\) uint8"):
        chunk(policy, bad)


def test_unknown_unnorm_key_lists_the_available_ones():
    with pytest.raises(ValueError, match=r"unknown unnorm key 'fractal20220817_data'.*bridge_orig/1\.0\.0"):
        load("tiny", unnorm_key="fractal20220817_data")


def test_unsupported_dtype():
    with pytest.raises(ValueError, match="unknown dtype 'int8'; choose from float32, bfloat16, float16"):
        load("tiny", dtype="int8")


def write_tiny_config(folder, **changes):
    tokenizer = tiny_tokenizer()
    config = tiny_config_dict(tokenizer.get_vocab_size(), tokenizer.token_to_id("<image>"))
    (folder / "config.json").write_text(json.dumps({**config, **changes}))


def test_config_of_another_model_type(tmp_path):
    write_tiny_config(tmp_path, model_type="paligemma")
    with pytest.raises(SpatialVLAConfigError, match=r"model_type 'paligemma'.*'spatialvla'"):
        load(tmp_path)


def test_missing_folder():
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load("./no/such/checkpoint")


def copy_configs(source, destination):
    """Copies a checkpoint folder's json files (config, tokenizer, processor); returns ``source``."""
    for item in source.iterdir():
        if item.suffix == ".json":
            shutil.copy(item, destination)
    return source


def test_weights_that_do_not_fit_are_named(tmp_path):
    weights = load_file(copy_configs(shared_path("fixtures", "spatialvla-tiny-a"), tmp_path) / "model.safetensors")
    del weights["multi_modal_projector.linear.bias"]
    weights["vision_tower.vision_model.head.probe"] = torch.zeros(1)
    weights["language_model.model.norm.weight"] = torch.zeros(3)
    save_file(weights, tmp_path / "model.safetensors")
    with pytest.raises(CheckpointMismatchError) as error:
        load(tmp_path)
    message = str(error.value)
    assert "missing keys (1): multi_modal_projector.linear.bias" in message
    assert "unexpected keys (1): vision_tower.vision_model.head.probe" in message
    assert "shape mismatches (1): language_model.model.norm.weight (3,) vs (64,)" in message


@pytest.mark.slow
def test_zoe_checkpoint_in_bfloat16(image):
    """The real checkpoints' dtype and path (ZoeDepth on): loads, runs and keeps every tensor in bf16."""
    policy = load(shared_path("fixtures", "spatialvla-tiny-zoe"), dtype=torch.bfloat16)
    assert {p.dtype for p in policy.model.parameters()} == {torch.bfloat16}
    predicted = chunk(policy, image)
    assert predicted.shape == (4, 7) and np.isfinite(predicted).all()


def test_sharded_checkpoint_loads_like_the_single_file(tmp_path):
    """The official checkpoints are sharded (model.safetensors.index.json): same tensors, same model."""
    source = copy_configs(shared_path("fixtures", "spatialvla-tiny-a"), tmp_path)
    weights = load_file(source / "model.safetensors")
    names = sorted(weights)
    shards = {"model-00001-of-00002.safetensors": names[::2], "model-00002-of-00002.safetensors": names[1::2]}
    for shard, keys in shards.items():
        save_file({key: weights[key] for key in keys}, tmp_path / shard)
    index = {"metadata": {}, "weight_map": {key: shard for shard, keys in shards.items() for key in keys}}
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps(index))
    sharded, single = load(tmp_path).model.state_dict(), load(source).model.state_dict()
    assert sharded.keys() == single.keys()
    assert all(torch.equal(sharded[name], single[name]) for name in single)


def test_in_place_softcapped_attention_is_bit_identical_to_eager(image):
    """The Gemma2 attention the model registers (scores updated in place) gives exactly transformers' eager logits,
    over a left-padded batch (mask added) and the cached decode steps."""
    policy = load("tiny")
    text = policy.model.language_model.config
    assert text._attn_implementation == SOFTCAPPED_ATTENTION and text.attn_logit_softcapping
    images = [image, np.roll(image, 40, axis=1)]
    instructions = [INSTRUCTION, "put the spoon on the towel"]

    def logits_rows():
        rows = []

        def choose(positions, logits, vocabs, samples=None, greedy_ids=None):
            rows.append(logits.clone())
            return logits.argmax(-1).tolist()

        policy.token_loop([Observation(*sample, np.zeros(7), 1.0, np.zeros(8))
                           for sample in zip(images, instructions, strict=True)])(choose)
        return torch.stack(rows)

    ours = logits_rows()
    text._attn_implementation = "eager"
    assert torch.equal(ours, logits_rows())
