"""Training: the real tokenisation, a falling loss, an exact resume, and a checkpoint that ``load`` plays."""

from __future__ import annotations

import json

import numpy as np
import pytest
from safetensors.torch import load_file

from policies.spatialvla.loading import load
from policies.spatialvla.processing import ActionStatistics
from policies.spatialvla.tiny import gaussian_bin_policy
from simpler_scale.reference.dataset import action_statistics, read_frames
from simpler_scale.reference.training import (
    LOG,
    STATE,
    TrainSettings,
    fit_gaussians,
    train,
)

pytestmark = pytest.mark.sim


def settings(folder, steps: int) -> TrainSettings:
    return TrainSettings(str(folder), None, steps, batch_size=8, learning_rate=3e-3, warmup=2)


def test_training_lowers_the_loss_and_writes_a_checkpoint_that_plays(demo_folder, tmp_path, bridge_envs):
    out = tmp_path / "ckpt"
    train(out, settings(demo_folder, 12), log_every=1, save_every=100)
    log = [json.loads(line) for line in (out / LOG).read_text().splitlines()]
    assert [r["step"] for r in log] == list(range(1, 13))
    assert log[-1]["loss"] < 0.5 * log[0]["loss"]
    frames = read_frames(demo_folder)
    statistics = action_statistics(frames.actions)
    normalized = ActionStatistics.from_dict(statistics).normalize(frames.actions.astype(np.float64))
    processor_config = json.loads((out / "processor_config.json").read_text())
    assert processor_config["bin_policy"] == gaussian_bin_policy(fit_gaussians(normalized))  # fitted to the data
    assert processor_config["statistics"]["bridge_orig/1.0.0"]["action"] == statistics
    policy = load(out)
    assert policy.processor.image_size == 112 and policy.model.config.num_image_tokens == 64
    policy.reset(1)
    action = policy.act_batch([bridge_envs["carrot"].reset(0, seed=0)])[0]
    assert action.shape == (7,) and np.all(np.isfinite(action))


def test_an_interrupted_run_resumes_to_the_same_weights(demo_folder, tmp_path):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    train(straight, settings(demo_folder, 6), save_every=100)

    def interrupt(record):
        if record["step"] == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(resumed, settings(demo_folder, 6), interrupt, log_every=2, save_every=2)
    assert json.loads((resumed / STATE / "state.json").read_text())["step"] == 2  # saved at 2, stopped at 4
    train(resumed, settings(demo_folder, 6))
    first, second = load_file(str(straight / "model.safetensors")), load_file(str(resumed / "model.safetensors"))
    assert first.keys() == second.keys()
    for name in first:
        np.testing.assert_array_equal(first[name].numpy(), second[name].numpy(), err_msg=name)
