"""Demonstrations: real expert episodes on held-out layouts, in the documented format, resumable."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from envs.layouts import Layout
from simpler_scale.reference.dataset import (
    STATISTICS_FILE,
    DatasetError,
    read_frames,
    read_layouts,
    shard_path,
)
from simpler_scale.reference.demos import DemoSettings, check_resumable, pending
from tests.reference.conftest import SETTINGS

pytestmark = pytest.mark.sim


def test_a_demonstration_is_a_successful_episode_of_consecutive_frames(demo_folder):
    frames = read_frames(demo_folder)
    assert set(frames.tasks) == {"carrot"} and set(frames.instructions) == {"put carrot on plate"}
    np.testing.assert_array_equal(frames.frames, np.arange(len(frames)))
    assert 20 <= len(frames) <= 60  # the expert needs ~25 steps, plus its hold
    assert frames.images.shape[1:] == (112, 112, 3) and frames.images.dtype == np.uint8
    assert frames.images.std() > 10  # a rendered scene, not a blank frame
    assert set(frames.actions[:, 6]) == {0.0, 1.0}  # it opened, closed and opened the gripper
    assert np.abs(frames.actions[:, :3]).max() <= 0.035 + 1e-6  # the expert's largest step
    statistics = json.loads((demo_folder / STATISTICS_FILE).read_text())["action"]
    assert np.all(np.asarray(statistics["q01"]) <= np.asarray(statistics["q99"]))
    assert statistics["num_frames"] == len(frames) and statistics["mask"][6] is False


def test_the_training_layouts_are_none_of_the_evaluation_setups(demo_folder, bridge_envs):
    tables = bridge_envs["carrot"].setup_tables()
    layouts = read_layouts(demo_folder)
    assert list(layouts) == [("carrot", 0)]
    for placement in layouts.values():
        layout = Layout(placement[:6].reshape(2, 3), placement[6:].reshape(2, 4))
        assert tables.is_held_out(layout)
        assert not any(np.allclose(layout.xyz, tables.setup(e).xyz) for e in range(24))


def test_chunk_labels_stay_within_their_demonstration(demo_folder):
    frames = read_frames(demo_folder)
    labels = frames.chunk_labels(4)
    np.testing.assert_array_equal(labels[:, 0], frames.actions)
    np.testing.assert_array_equal(labels[:-3, 3], frames.actions[3:])
    np.testing.assert_array_equal(labels[-1], np.repeat(frames.actions[-1:], 4, axis=0))  # the last one repeated


def test_a_rerun_keeps_the_shards_and_other_settings_are_refused(demo_folder):
    written = shard_path(demo_folder, "carrot", 0).stat().st_mtime_ns
    assert pending(demo_folder, SETTINGS) == []
    check_resumable(demo_folder, SETTINGS)
    assert shard_path(demo_folder, "carrot", 0).stat().st_mtime_ns == written
    noisier = DemoSettings(**{**SETTINGS.__dict__, "noise": 0.5})
    with pytest.raises(DatasetError, match="noise"):
        check_resumable(demo_folder, noisier)


def test_the_command_refuses_bad_settings_in_one_line(tmp_path, demo_folder):
    result = subprocess.run([sys.executable, "-m", "simpler_scale.demos", "--out", str(demo_folder),
                             "--tasks", "carrot", "--episodes", "1", "--noise", "0.1"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.splitlines()[-1].startswith("error: ") and "noise" in result.stderr.splitlines()[-1]
    result = subprocess.run([sys.executable, "-m", "simpler_scale.demos", "--out", str(tmp_path / "d"),
                             "--tasks", "teapot"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and result.stderr.strip().startswith("error: unknown task 'teapot'")
