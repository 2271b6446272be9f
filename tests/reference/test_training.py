"""Training: the real tokenisation, a falling loss, an exact resume, and a checkpoint that ``load`` plays."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from policies.spatialvla.loading import load
from policies.spatialvla.processing import ActionStatistics
from policies.spatialvla.tiny import gaussian_bin_policy
from simpler_scale.reference.dataset import Frames, action_statistics, read_frames
from simpler_scale.reference.training import (
    LOG,
    MODEL_SIZES,
    STATE,
    TrainSettings,
    fit_gaussians,
    loss_and_accuracy,
    new_model,
    token_labels,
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


def test_no_ops_are_the_frames_that_command_nothing_new():
    move, still = [0.02, 0, -0.01, 0, 0, 0], [0.0004, 0, 0, 0, 0, 0]  # under a millimetre counts as still
    actions = np.array([[*move, 1], [*still, 1], [*still, 0], [*still, 0], [*still, 0], [*move, 0]], np.float32)
    frames = Frames(np.array(["carrot"] * 4 + ["spoon"] * 2), np.array([0, 0, 0, 0, 0, 0]), np.arange(6),
                    np.array([""] * 6), np.zeros((6, 1, 1, 3), np.uint8), actions)
    # a wait; the gripper's close command is not one; a wait while it closes; the first frame of a demo never is
    assert frames.no_ops().tolist() == [False, True, False, True, False, False]


def test_the_no_op_weight_weights_each_sample_of_the_loss(demo_folder):
    frames = read_frames(demo_folder)
    trained = new_model(frames, TrainSettings(str(demo_folder), None, 1).size, seed=0)
    labels = token_labels(frames, trained.processor)
    prompts = [trained.processor.prompt_ids(text) for text in frames.instructions]

    def loss(index, weights=None):
        return float(loss_and_accuracy(trained.model, trained.processor, frames.images[index],
                                       [prompts[i] for i in index], labels[index], weights)[0])

    separate = [loss([i]) for i in range(3)]
    assert loss([0, 1, 2]) == pytest.approx(np.mean(separate), rel=1e-5)
    assert loss([0, 1, 2], torch.tensor([1.0, 0.2, 1.0])) == pytest.approx(
        (separate[0] + 0.2 * separate[1] + separate[2]) / 2.2, rel=1e-5)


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


def test_the_command_trains_the_named_size_and_refuses_bad_settings(demo_folder, tmp_path):
    command = [sys.executable, "-m", "simpler_scale.train", "--data", str(demo_folder), "--steps", "1",
               "--batch-size", "4", "--no-progress"]
    result = subprocess.run([*command, "--out", str(tmp_path / "base"), "--size", "base"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    vision = json.loads((tmp_path / "base" / "config.json").read_text())["vision_config"]
    base = MODEL_SIZES["base"]
    assert (vision["hidden_size"], vision["num_hidden_layers"]) == (base.vision_width, base.vision_layers)
    for flag, value in (("--size", "huge"), ("--no-op-weight", "0")):
        result = subprocess.run([*command, "--out", str(tmp_path / "refused"), flag, value],
                                capture_output=True, text=True, timeout=120)
        assert result.returncode == 2 and flag in result.stderr and not (tmp_path / "refused").exists()
