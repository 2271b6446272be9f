"""What training relies on: the teacher-forced pass equals the policy's own decoding, and the action bins invert."""

from __future__ import annotations

import numpy as np
import torch

from policies.spatialvla.tiny import build_tiny_policy


def test_the_teacher_forced_pass_gives_the_logits_of_prefill_and_decoding():
    policy = build_tiny_policy()
    model, processor = policy.model, policy.processor
    rng = np.random.default_rng(0)
    pixels = processor.pixels_of_resized(rng.integers(0, 256, (2, 224, 224, 3), dtype=np.uint8))
    prompts = [processor.prompt_ids("put carrot on plate"), processor.prompt_ids("put the spoon on the towel")]
    ids = torch.from_numpy(np.stack([processor.action_tokenizer.encode(rng.uniform(-1, 1, (4, 7)))
                                     for _ in range(2)]))
    with torch.no_grad():
        features = model.image_features(pixels, processor.intrinsic)
        forced = model.teacher_forced_logits(prompts, features, ids)  # prompts of two lengths: left padding too
        logits, state = model.prefill(prompts, features)
        decoded = [logits] + [model.decode_step(ids[:, k].tolist(), state) for k in range(ids.shape[1] - 1)]
    torch.testing.assert_close(forced, torch.stack(decoded, 1), atol=2e-5, rtol=0)


def test_encoding_finds_the_bin_that_decoding_reads():
    tokenizer = build_tiny_policy().processor.action_tokenizer
    rng = np.random.default_rng(1)
    steps = np.stack([rng.integers(s.start, s.stop, 200) for s in tokenizer.slices], 1)
    decoded = tokenizer.decode(steps.reshape(-1))
    inside = np.all(np.abs(decoded[:, :3]) < 1, axis=1)  # a midpoint outside the cube decodes clipped: not invertible
    assert inside.sum() > 100
    np.testing.assert_array_equal(tokenizer.encode(decoded[inside]), steps[inside].reshape(-1))
