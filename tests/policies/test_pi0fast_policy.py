"""The π0-FAST adapter end to end on the untrained tiny model: Bridge I/O, chunked execution, decoding methods."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from transformers.models.siglip.modeling_siglip import SiglipAttention

import policies
from policies.checkpoints import CheckpointNotFoundError
from policies.chunking import ChunkBroker
from policies.pi0fast import load
from policies.pi0fast.policy import Pi0FastPolicy
from simpler_scale.core.methods import build_method, one_episode
from simpler_scale.core.policy import ChunkPredictor
from simpler_scale.core.types import Observation


@pytest.fixture(scope="module")
def policy() -> Pi0FastPolicy:
    return load("tiny")


@pytest.fixture()
def observation() -> Observation:
    rng = np.random.default_rng(3)
    return Observation(image=rng.integers(0, 256, (480, 640, 3), dtype=np.uint8),
                       instruction="put the spoon on the towel", ee_pose=np.array([0.3, 0, 0.1, 1, 0, 0, 0.0]),
                       gripper_opening=1.0, state=np.array([0.3, 0.01, 0.12, 0.0, 0.05, -0.1, 0.0, 1.0]))


def test_tiny_builds_without_files_and_is_a_predictor(policy):
    assert isinstance(policy, ChunkPredictor)
    assert (policy.name, policy.checkpoint) == ("pi0fast", "tiny")
    modules = policy.vision_attention_modules()
    assert len(modules) == policy.model.paligemma.config.vision_config.num_hidden_layers
    assert all(isinstance(m, SiglipAttention) for m in modules)
    assert policies.POLICIES["pi0fast"] == "policies.pi0fast"


def test_fast_slice_is_the_mapped_fast_id_range(policy):
    vocab, skip, n = policy.config.vocab_size, policy.config.fast_skip_tokens, policy.fast.bpe_vocab_size
    assert len(policy.fast_slice) == n
    assert policy.fast_slice.to_vocab_id(0) == vocab - 1 - skip - (n - 1)  # FAST id n-1
    assert policy.fast_slice.stop - 1 == vocab - 1 - skip  # FAST id 0
    generated = [vocab - 1 - skip - fast for fast in (0, 5, n - 1)] + [policy.text.end_id, 17]
    assert policy.fast_ids(generated) == [0, 5, n - 1]


def test_act_returns_a_bridge_action_and_requeries_every_four_steps(policy, observation):
    episode = ChunkBroker(policy)
    calls = []
    for _ in range(9):
        action = (step := episode.act_batch([observation])).actions[0]
        assert action.shape == (7,) and np.isfinite(action).all() and action[6] in (-1.0, 1.0)
        calls.append(step.traces[0] is not None)
    assert calls == [True, False, False, False, True, False, False, False, True]


def test_predict_chunk_is_deterministic_greedy_and_unnormalised(policy, observation):
    prediction = policy.predict_chunks([observation])
    first, ids = prediction.chunks[0], prediction.ids[0]
    again = policy.predict_chunks([observation])
    assert first.shape == (5, 7) and prediction.decode_failed == [False]
    np.testing.assert_array_equal(first, again.chunks[0])
    assert again.ids[0] == ids
    assert all(t.tau is None for t in prediction.traces[0].tokens)
    normalized = policy.decode_actions(ids)
    assert not np.allclose(normalized, 0)  # the tiny model emits real FAST tokens
    np.testing.assert_allclose(first, policy.unnormalize(normalized))


def test_scale_samples_only_the_first_five_fast_positions(policy, observation):
    method = build_method("scale", sampled_positions=5, T0=0.3, alpha=0.66)
    for _ in range(3):
        trace = policy.predict_chunks([observation], [method]).traces[0]
        tokens = trace.tokens
        assert len(tokens) > 5 and [t.position for t in tokens] == list(range(len(tokens)))
        assert all(t.tau is not None and t.active and policy.fast_slice.contains(t.token_id) for t in tokens[:5])
        assert all(t.tau is None and not t.active for t in tokens[5:])
        assert all(t.factor == "fast" for t in tokens)
    assert method.controller.steps == 3  # the EMA folds once per model call
    assert trace.ema is not None and trace.gamma != 1.0


def test_vision_temperature_applies_inside_generate(policy, observation):
    method = build_method("scale", sampled_positions=5)
    method.controller.gamma = 2.0
    module = policy.vision_attention_modules()[0]
    seen = []

    def query_scaling(m, args, kwargs, output):  # the queries q_proj hands the attention, over the plain projection
        hidden = args[0] if args else kwargs["hidden_states"]
        seen.append(float((m.q_proj(hidden) / torch.nn.functional.linear(hidden, m.q_proj.weight, m.q_proj.bias))
                          .mean()))

    handle = module.register_forward_hook(query_scaling, with_kwargs=True)
    try:
        trace = policy.predict_chunks([observation], [method]).traces[0]
    finally:
        handle.remove()
    assert seen == [pytest.approx(1 / 2.0)] and not module.q_proj._forward_hooks
    assert trace.gamma == 2.0


def test_structural_tokens_are_greedy_and_untraced(policy, observation, monkeypatch):
    """Logits whose top choices spell "Action: ", two FAST tokens, then "|": only the FAST ones get the slice."""
    fast = policy.fast_slice.start + 3
    tops = [*policy.text.action_prefix_ids, fast, fast + 1, policy.text.end_id]
    vocab = policy.config.vocab_size

    def logits_for(step):
        row = torch.zeros(vocab)
        row[tops[step]] = 5.0
        return row

    state = {"step": 0}
    monkeypatch.setattr(policy.model, "prefill", lambda prefixes: (logits_for(0)[None], None))

    def extend(tokens, generation):
        state["step"] += 1
        return logits_for(state["step"])[None]

    monkeypatch.setattr(policy.model, "extend", extend)
    seen = []

    def choose(position, logits, vocab_slice):
        seen.append((position, vocab_slice))
        return int(logits.argmax())

    generated = policy.token_loop([observation])(one_episode(choose))[0]
    assert generated == tops
    assert seen == [(0, None), (0, None), (0, None), (0, policy.fast_slice), (1, policy.fast_slice), (2, None)]
    assert policy.fast_ids(generated) == [policy.config.vocab_size - 1 - policy.config.fast_skip_tokens - t
                                          for t in (fast, fast + 1)]


def test_openpi_format_without_an_action_prefix_decodes_to_zeros_and_fails(observation, caplog):
    openpi = load("tiny", prompt_format="openpi")
    prepared = openpi.prepare(replace(observation, instruction="Put_The Spoon"))
    assert prepared.prompt.startswith("Task: put the spoon, State: ")
    generated = [openpi.fast_slice.start, openpi.text.end_id]
    normalized = openpi.decode_actions(generated)
    np.testing.assert_array_equal(normalized, np.zeros((5, 7)))
    assert openpi.try_decode_actions(generated) is None and "no 'Action:' part" in caplog.text


def test_decode_failures_are_flagged_per_episode_on_the_calls_that_failed(observation):
    """The untrained tiny model writes no "Action:" part, which the openpi format requires: every call fails."""
    openpi = load("tiny", prompt_format="openpi")
    prediction = openpi.predict_chunks([observation])
    assert prediction.decode_failed == [True]
    np.testing.assert_array_equal(prediction.chunks[0], openpi.unnormalize(np.zeros((5, 7))))  # the zero chunk
    episodes = ChunkBroker(openpi)
    episodes.reset(2)
    failed = [episodes.act_batch([observation, replace(observation, instruction="wipe")]).decode_failed
              for _ in range(5)]  # calls at steps 0 and 4
    assert failed == [[True, True], [False, False], [False, False], [False, False], [True, True]]


def test_bad_inputs_are_clear_errors(policy, observation):
    with pytest.raises(ValueError, match="uint8 RGB"):
        policy.predict_chunks([replace(observation, image=observation.image.astype(np.float32))])
    with pytest.raises(ValueError, match="uint8 RGB"):
        policy.predict_chunks([replace(observation, image=observation.image[..., :2])])
    with pytest.raises(ValueError, match=r"\(8,\) vector"):
        policy.predict_chunks([replace(observation, state=observation.state[:7])])
    with pytest.raises(ValueError, match="finite"):
        policy.predict_chunks([replace(observation, state=np.full(8, np.nan))])
    with pytest.raises(ValueError, match="instruction must be a string"):
        policy.predict_chunks([replace(observation, instruction=None)])
    with pytest.raises(ValueError, match="no default checkpoint"):
        load()
    with pytest.raises(CheckpointNotFoundError):
        load("/no/such/pi0fast/folder")
    with pytest.raises(ValueError, match="execute_steps"):
        load("tiny", execute_steps=6)
    with pytest.raises(ValueError, match="unknown π0-FAST setting"):
        load("tiny", prompt_style="openpi")
    with pytest.raises(ValueError, match="unknown prompt_format"):
        load("tiny", prompt_format="chat")
    with pytest.raises(ValueError, match="unknown dtype"):
        load("tiny", dtype="float8")
