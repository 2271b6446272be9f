"""Batched model calls equal unbatched ones, per sample, on the parity fixtures (../shared/fixtures).

Each batch mixes images, instructions (prompts of different lengths, so the left padding is exercised), states and
vision temperatures γ; every sample's logits at every generated position must equal its own unbatched call's within
1e-5 of the logits' scale (float32), and the greedy ids must be identical. (Float32 GEMMs round differently for
different batch sizes: even a batch of identical prompts at γ = 1 differs from B = 1 by ~2e-5 on logits of
magnitude ~29, i.e. ~6e-7 relative; padding and per-sample γ add nothing measurable to that.)
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from policies.chunking import ChunkBroker
from policies.openvla import load as load_openvla
from policies.pi0fast import load as load_pi0fast
from policies.spatialvla import load as load_spatialvla
from simpler_scale.core.attention import AttentionTemperature
from simpler_scale.core.methods import build_method, one_episode
from simpler_scale.core.types import Observation
from tests.conftest import shared_path

pytestmark = pytest.mark.slow
RELATIVE_TOLERANCE = 1e-5
GAMMAS = [1.0, 2.0, 0.5]


def recorder(batch: int):
    """A greedy batch chooser keeping every sample's logits rows, and the rows it kept."""
    rows: list[list[torch.Tensor]] = [[] for _ in range(batch)]

    def choose(positions, logits, vocabs, samples=None, greedy_ids=None):
        for i, sample in enumerate(range(batch) if samples is None else samples):
            rows[sample].append(logits[i].clone())
        return logits.argmax(-1).tolist()

    return choose, rows


def single_recorder():
    rows: list[torch.Tensor] = []

    def choose(position, logits, vocab):
        rows.append(logits.clone())
        return int(logits.argmax())

    return choose, rows


def assert_samples_match(batched_ids, batched_rows, singles):
    for b, (ids, rows) in enumerate(singles):
        assert batched_ids[b] == ids, f"sample {b}"
        got, expected = torch.stack(batched_rows[b]), torch.stack(rows)
        assert got.shape == expected.shape
        scale = expected.abs().max()
        assert (got - expected).abs().max() <= RELATIVE_TOLERANCE * scale, f"sample {b}"


def observed(image: np.ndarray, instruction: str, state: np.ndarray | None = None) -> Observation:
    return Observation(image, instruction, np.zeros(7), 1.0, np.zeros(8) if state is None else state)


def images(first: np.ndarray) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    return [first, rng.integers(0, 256, first.shape, dtype=np.uint8), np.ascontiguousarray(first[::-1])]


def assert_batched_call_equals_single_calls(policy, observations) -> None:
    """One batched token loop under per-sample γ gives each sample the ids and logits of its own call."""
    attention = AttentionTemperature(policy.vision_attention_modules())
    choose, rows = recorder(len(observations))
    with attention.applied(GAMMAS):
        ids = policy.token_loop(observations)(choose)
    singles = []
    for observation, gamma in zip(observations, GAMMAS, strict=True):
        single, single_rows = single_recorder()
        with attention.applied(gamma):
            singles.append((policy.token_loop([observation])(one_episode(single))[0], single_rows))
    assert_samples_match(ids, rows, singles)


@pytest.mark.parametrize("name", ["spatialvla-tiny-a", "spatialvla-tiny-zoe"])
def test_spatialvla_batched_logits_equal_unbatched(name):
    folder = shared_path("fixtures", name)
    policy = load_spatialvla(folder)
    frames = images(np.asarray(Image.open(folder / "input_image.png").convert("RGB")))
    instructions = ["put carrot on plate", "put the spoon on the towel", "stack the green block on the yellow block"]
    assert len({len(policy.processor.prompt_ids(t).reshape(-1)) for t in instructions}) == 3
    observations = [observed(*sample) for sample in zip(frames, instructions, strict=True)]
    assert_batched_call_equals_single_calls(policy, observations)


def test_pi0fast_batched_logits_equal_unbatched():
    folder = shared_path("fixtures", "pi0fast-tiny-a", "model")
    policy = load_pi0fast(str(folder))
    reference = json.loads((folder / "model_reference.json").read_text())["inputs"]
    frames = images(np.array(Image.open(folder / reference[0]["image_png"]).convert("RGB")))
    instructions = [reference[0]["task"], reference[1]["task"], "open the drawer"]
    states = [np.array(reference[0]["state_raw"], np.float32), np.array(reference[1]["state_raw"], np.float32),
              np.array(reference[0]["state_raw"], np.float32) * 0.5]
    observations = [observed(*sample) for sample in zip(frames, instructions, states, strict=True)]
    assert len({sum(policy.prepare(o).prompt_mask) for o in observations}) > 1  # prompts of different lengths
    assert_batched_call_equals_single_calls(policy, observations)


def test_openvla_batched_logits_equal_unbatched():
    folder = shared_path("fixtures", "openvla-tiny-a")
    policy = load_openvla(folder)
    frames = images(np.asarray(Image.open(folder / "obs0.png").convert("RGB")))
    instructions = ["put carrot on plate", "put the spoon on the towel", "stack the green block on the yellow block"]
    assert len({len(policy.processor.prompt_ids(t)) for t in instructions}) == 3
    observations = [observed(*sample) for sample in zip(frames, instructions, strict=True)]
    assert_batched_call_equals_single_calls(policy, observations)


def test_pi0fast_queues_and_traces_are_per_episode():
    """A batch of act_batch calls gives each episode the actions and traces of its own run."""
    folder = shared_path("fixtures", "pi0fast-tiny-a", "model")
    policy = ChunkBroker(load_pi0fast(str(folder)))
    rng = np.random.default_rng(0)
    observations = [Observation(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), text, np.zeros(7), 1.0,
                                rng.normal(size=8).astype(np.float32)) for text in ("pick up the cube", "wipe")]

    def methods():
        made = [build_method("scale", sampled_positions=5), build_method("scale", sampled_positions=5)]
        for seed, method in enumerate(made):
            method.reset(seed)
        return made

    batch_methods = methods()
    policy.reset(2)
    batched = [policy.act_batch(observations, batch_methods) for _ in range(6)]
    for b, method in enumerate(methods()):
        policy.reset()
        alone = [policy.act_batch([observations[b]], [method]) for _ in range(6)]
        np.testing.assert_allclose(np.stack([a.actions[b] for a in batched]), np.stack([a.actions[0] for a in alone]),
                                   atol=1e-5)
        assert [a.traces[b] is None for a in batched] == [a.traces[0] is None for a in alone]
        for together, single in zip(batched, alone, strict=True):
            if single.traces[0] is not None:
                assert together.traces[b].gamma == pytest.approx(single.traces[0].gamma, abs=1e-5)
                assert together.traces[b].u == pytest.approx(single.traces[0].u, abs=1e-5)
        assert batch_methods[b].controller.ema == pytest.approx(method.controller.ema, abs=1e-5)
