"""Training: the real tokenisation, a falling loss, an exact resume, and a checkpoint that ``load`` plays."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import replace

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from safetensors.torch import load_file

from policies.chunking import ChunkBroker
from policies.spatialvla.loading import SHIPPED_FOLDER, load
from policies.spatialvla.processing import ActionStatistics
from policies.spatialvla.tiny import gaussian_bin_policy
from simpler_scale.imitation.dataset import (
    SHARDS,
    DatasetError,
    Frames,
    action_statistics,
    decode_image,
    encode_image,
    read_folders,
    read_frames,
)
from simpler_scale.imitation.training import (
    LOG,
    MODEL_SIZES,
    STATE,
    SceneTarget,
    SoftTargets,
    TrainSettings,
    decoded_values,
    final_hidden_states,
    fit_gaussians,
    loss_and_accuracy,
    new_model,
    shifted,
    token_labels,
    train,
    trim_log,
)
from simpler_scale.train import main as train_main
from tests.imitation.conftest import refusal

pytestmark = pytest.mark.sim


def settings(folder, steps: int) -> TrainSettings:
    return TrainSettings((str(folder),), None, steps, batch_size=8, learning_rate=3e-3, warmup=2)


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
    action = ChunkBroker(policy).act_batch([bridge_envs["carrot"].reset(0, seed=0)]).actions[0]
    assert action.shape == (7,) and np.all(np.isfinite(action))


def test_folders_trained_as_one_set_keep_their_demonstrations_apart(demo_folder):
    frames = read_frames(demo_folder)
    both = read_folders([demo_folder, demo_folder])  # two folders whose demonstrations are both numbered from 0
    assert len(both) == 2 * len(frames) and both.demo_starts().sum() == 2 * frames.demo_starts().sum()
    for name in ("tasks", "frames", "instructions", "images", "actions", "scene"):  # each folder's frames, whole
        np.testing.assert_array_equal(getattr(both, name), np.concatenate([getattr(frames, name)] * 2))
    np.testing.assert_array_equal(both.demos, np.concatenate([frames.demos, frames.demos + frames.demos.max() + 1]))
    labels = both.chunk_labels(4)
    np.testing.assert_array_equal(labels[len(frames) - 1], np.repeat(frames.actions[-1:], 4, axis=0))  # no run-on
    np.testing.assert_array_equal(labels[len(frames):], frames.chunk_labels(4))


def test_folders_of_different_image_sizes_are_refused(demo_folder, tmp_path):
    smaller = tmp_path / "demos-56px"
    shutil.copytree(demo_folder, smaller)
    for path in (smaller / SHARDS).glob("*.parquet"):
        table = pq.read_table(path)
        pngs = [encode_image(cv2.resize(decode_image(png), (56, 56), interpolation=cv2.INTER_AREA))
                for png in table["image"].to_pylist()]
        pq.write_table(table.set_column(table.schema.get_field_index("image"), "image", pa.array(pngs)), path)
    assert read_frames(smaller).images.shape[1:] == (56, 56, 3)
    with pytest.raises(DatasetError, match=r"different sizes \(112 px, 56 px in "):
        read_folders([demo_folder, smaller])


def test_no_ops_are_the_frames_that_command_nothing_new():
    move, still = [0.02, 0, -0.01, 0, 0, 0], [0.0004, 0, 0, 0, 0, 0]  # under a millimetre counts as still
    actions = np.array([[*move, 1], [*still, 1], [*still, 0], [*still, 0], [*still, 0], [*move, 0]], np.float32)
    frames = Frames(np.array(["carrot"] * 4 + ["spoon"] * 2), np.array([0, 0, 0, 0, 0, 0]), np.arange(6),
                    np.array([""] * 6), np.zeros((6, 1, 1, 3), np.uint8), actions, np.zeros((6, 3, 3), np.float32))
    # a wait; the gripper's close command is not one; a wait while it closes; the first frame of a demo never is
    assert frames.no_ops().tolist() == [False, True, False, True, False, False]


def test_the_no_op_weight_weights_each_sample_of_the_loss(demo_folder):
    frames = read_frames(demo_folder)
    trained = new_model(frames, TrainSettings((str(demo_folder),), None, 1).size, seed=0)
    labels = token_labels(frames, trained.processor)
    prompts = [trained.processor.prompt_ids(text) for text in frames.instructions]

    def loss(index, weights=None):
        return float(loss_and_accuracy(trained.model, trained.processor, frames.images[index],
                                       [prompts[i] for i in index], labels[index], weights)[0])

    separate = [loss([i]) for i in range(3)]
    assert loss([0, 1, 2]) == pytest.approx(np.mean(separate), rel=1e-5)
    assert loss([0, 1, 2], torch.tensor([1.0, 0.2, 1.0])) == pytest.approx(
        (separate[0] + 0.2 * separate[1] + separate[2]) / 2.2, rel=1e-5)


def test_soft_targets_put_most_mass_on_the_label_and_spread_the_rest_over_nearby_bins(demo_folder):
    frames = read_frames(demo_folder)
    trained = new_model(frames, TrainSettings((str(demo_folder),), None, 1).size, seed=0)
    processor, vocabulary = trained.processor, trained.model.config.text.vocab_size
    labels = token_labels(frames, processor)[:8]
    targets = SoftTargets(processor, 0.1, vocabulary)(labels)
    assert targets.shape == (8, 12, vocabulary)
    torch.testing.assert_close(targets.sum(-1), torch.ones(8, 12))
    tokenizer = processor.action_tokenizer
    for factor, block in enumerate(tokenizer.slices):
        rows = targets[:, factor::3]
        assert torch.all(rows[..., :block.start] == 0) and torch.all(rows[..., block.stop:] == 0)  # its own block
        assert torch.equal(rows.argmax(-1), labels[:, factor::3])  # the label's bin weighs most
    assert torch.equal(targets[:, 2::3], torch.nn.functional.one_hot(labels[:, 2::3], vocabulary).float())
    translation = tokenizer.slices[0]
    label, target = int(labels[0, 0]), targets[0, 0, translation.start:translation.stop]
    xyz = tokenizer.decode(np.array([[t, 0, 0] for t in range(translation.start, translation.stop)]).ravel())[:, :3]
    distance = torch.from_numpy(np.linalg.norm(xyz - xyz[label - translation.start], axis=1))
    assert target.max() < 0.9 and target[distance < 0.3].sum() > 0.9  # spread over the nearby bins, not one-hot
    assert target[distance > 0.6].max() < 1e-6
    sharp = SoftTargets(processor, 1e-4, vocabulary)(labels)  # a tiny σ is the one-hot target
    torch.testing.assert_close(sharp, torch.nn.functional.one_hot(labels, vocabulary).float())


def test_smooth_action_rows_start_nearby_bins_alike_and_leave_the_rest(demo_folder):
    frames = read_frames(demo_folder)
    size = TrainSettings((str(demo_folder),), None, 1).size
    initial = new_model(frames, size, seed=0)
    plain, smooth = initial.model, new_model(frames, size, seed=0, action_rows=0.3).model
    blocks = decoded_values(initial.processor)
    for ids, values in blocks:
        rows = slice(ids.start, ids.stop)
        distance = torch.cdist(values, values)
        near, far = (distance > 0) & (distance < 0.1), distance > 1.0
        for name in ("language_model.lm_head.weight", "language_model.model.embed_tokens.weight"):
            random_rows, smooth_rows = plain.get_parameter(name)[rows], smooth.get_parameter(name)[rows]
            cosine = torch.nn.functional.normalize(smooth_rows, dim=1) @ torch.nn.functional.normalize(
                smooth_rows, dim=1).T
            assert cosine[near].mean() > 0.9 and cosine[far].abs().mean() < 0.2  # alike near, unrelated far
            torch.testing.assert_close(smooth_rows.norm(dim=1).mean(), random_rows.norm(dim=1).mean())
            random_cosine = torch.nn.functional.normalize(random_rows, dim=1) @ torch.nn.functional.normalize(
                random_rows, dim=1).T
            assert random_cosine[near].abs().mean() < 0.2  # what they replace: unrelated rows
    untouched = torch.ones(plain.config.text.vocab_size, dtype=torch.bool)
    for ids, _ in blocks:
        untouched[ids.start:ids.stop] = False
    for name, parameter in plain.named_parameters():
        other = smooth.get_parameter(name)
        if name.endswith(("lm_head.weight", "embed_tokens.weight")):
            assert torch.equal(parameter[untouched], other[untouched]), name
        else:
            assert torch.equal(parameter, other), name


def test_the_scene_target_is_learnt_alongside_and_not_exported(demo_folder, tmp_path):
    plain, aided = tmp_path / "plain", tmp_path / "aided"
    train(plain, settings(demo_folder, 2), save_every=100)
    aided_settings = replace(settings(demo_folder, 30), scene_weight=1.0)
    train(aided, aided_settings, save_every=100)
    assert "scene_loss" in json.loads((aided / LOG).read_text().splitlines()[-1])
    assert load_file(str(aided / "model.safetensors")).keys() == load_file(str(plain / "model.safetensors")).keys()
    frames = read_frames(demo_folder)

    def scene_loss(model, processor, head_weights=None):  # over every frame, at the first action token's state
        torch.manual_seed(0)
        head = SceneTarget(frames.scene, model.config.text.hidden_size)
        if head_weights is not None:
            head.load_state_dict(head_weights)
        with torch.no_grad(), final_hidden_states(model) as captured:
            loss_and_accuracy(model, processor, frames.images, [processor.prompt_ids(t) for t in frames.instructions],
                              token_labels(frames, processor))
            return float(head.loss(captured["hidden"][:, -12], np.arange(len(frames))))

    initial = new_model(frames, aided_settings.size, seed=0)
    trained = load(aided)
    before = scene_loss(initial.model, initial.processor)
    after = scene_loss(trained.model, trained.processor, load_file(str(aided / STATE / "scene.safetensors")))
    assert after < 0.9 * before  # learnt (0.51 → 0.43 in 30 steps here); the head stays in the training state only


def test_a_shift_moves_each_image_by_at_most_the_given_pixels():
    images = np.random.default_rng(0).integers(0, 255, (6, 16, 16, 3), dtype=np.uint8)
    assert shifted(images, 0, np.random.default_rng(1)) is images
    moved = shifted(images, 2, np.random.default_rng(1))
    assert moved.shape == images.shape and not np.array_equal(moved, images)
    for image, original in zip(moved, images, strict=True):  # the centre of each is the original's, offset ≤ 2
        assert any(np.array_equal(image[2 + dy:14 + dy, 2 + dx:14 + dx], original[2:14, 2:14])
                   for dy in range(-2, 3) for dx in range(-2, 3))
    np.testing.assert_array_equal(moved, shifted(images, 2, np.random.default_rng(1)))  # seeded


def test_an_interrupted_run_resumes_to_the_same_weights_and_one_log_record_per_step(demo_folder, tmp_path):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    # soft targets, shifts, smooth rows and the scene target resume as well
    six = replace(settings(demo_folder, 6), label_kernel=0.1, shift=2, action_rows=0.3, scene_weight=1.0)
    train(straight, six, save_every=100)

    def interrupt(record):
        if record["step"] == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(resumed, six, interrupt, log_every=2, save_every=2)
    assert json.loads((resumed / STATE / "state.json").read_text())["step"] == 2  # saved at 2, stopped at 4
    train(resumed, six)
    records = [json.loads(line) for line in (resumed / LOG).read_text().splitlines()]
    assert [record["step"] for record in records] == [2, 6]  # step 4's record went with the work redone
    assert records[1]["seconds"] >= records[0]["seconds"]  # the time goes on from the saved step
    first, second = load_file(str(straight / "model.safetensors")), load_file(str(resumed / "model.safetensors"))
    assert first.keys() == second.keys()
    for name in first:
        np.testing.assert_array_equal(first[name].numpy(), second[name].numpy(), err_msg=name)


def test_a_resume_trims_the_log_to_the_saved_step_and_past_a_record_cut_by_a_crash(tmp_path):
    log = tmp_path / LOG
    log.write_text("".join(json.dumps({"step": step, "loss": 1.0, "seconds": step / 10}) + "\n"
                           for step in (10, 20, 30)))
    assert trim_log(log, 20) == 2.0
    assert [json.loads(line)["step"] for line in log.read_text().splitlines()] == [10, 20]
    log.write_text(log.read_text() + '{"step": 30, "lo')
    assert trim_log(log, 20) == 2.0
    assert [json.loads(line)["step"] for line in log.read_text().splitlines()] == [10, 20]
    assert trim_log(tmp_path / "absent.jsonl", 0) == 0.0


def test_the_command_fine_tunes_a_shipped_checkpoint_by_name_and_keeps_its_tokenisation(demo_folder, tmp_path, capsys,
                                                                                       monkeypatch):
    monkeypatch.chdir(tmp_path)  # a bare name, with no folder of that name where the command runs
    out = tmp_path / "fine-tuned"
    code = train_main(["--init", "imitation-carrot", "--data", str(demo_folder), "--out", str(out), "--steps", "1",
                       "--batch-size", "4", "--no-progress"])
    assert code == 0, capsys.readouterr().err
    shipped = SHIPPED_FOLDER / "imitation-carrot"
    assert json.loads((out / "processor_config.json").read_text()) == json.loads(
        (shipped / "processor_config.json").read_text())
    assert json.loads((out / STATE / "state.json").read_text())["settings"]["init"] == str(shipped)


def test_the_command_trains_the_named_size_and_refuses_bad_settings(demo_folder, tmp_path, capsys):
    arguments = ["--data", str(demo_folder), "--steps", "1", "--batch-size", "4", "--no-progress"]
    result = subprocess.run([sys.executable, "-m", "simpler_scale.train", *arguments, "--out", str(tmp_path / "base"),
                             "--size", "base"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    vision = json.loads((tmp_path / "base" / "config.json").read_text())["vision_config"]
    base = MODEL_SIZES["base"]
    assert (vision["hidden_size"], vision["num_hidden_layers"]) == (base.vision_width, base.vision_layers)
    refused = ["--out", str(tmp_path / "refused")]
    for flag, value in (("--size", "huge"), ("--no-op-weight", "0"), ("--label-kernel", "-1"), ("--shift", "-1"),
                        ("--scene-weight", "-1"), ("--action-rows", "-0.1")):
        code, stderr = refusal(train_main, [*arguments, *refused, flag, value], capsys)
        assert code == 2 and flag in stderr.splitlines()[-1] and not (tmp_path / "refused").exists()
    code, stderr = refusal(train_main, [*arguments[:2], str(demo_folder), *arguments[2:], *refused], capsys)
    assert code == 2 and "--data names a folder twice" in stderr.splitlines()[-1]
