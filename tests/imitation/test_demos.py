"""Demonstrations: real expert episodes on held-out layouts, in the documented format, resumable."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from envs.layouts import Layout
from policies.spatialvla.loading import shipped_folder
from simpler_scale.demos import checked_driver
from simpler_scale.demos import main as demos_main
from simpler_scale.imitation.dataset import (
    META_FILE,
    SHARDS,
    STATISTICS_FILE,
    DatasetError,
    read_frames,
    shard_path,
)
from simpler_scale.imitation.demos import DemoSettings, check_resumable, driver_policy, pending, play_demo
from tests.imitation.conftest import SETTINGS, refusal

pytestmark = pytest.mark.sim


def read_layouts(folder) -> dict[tuple[str, int], np.ndarray]:
    """(task, demo) → the (14,) start placement of every demonstration in the folder's shards."""
    layouts = {}
    for path in sorted((folder / SHARDS).glob("*.parquet")):
        table = pq.read_table(path, columns=["task", "demo", "layout"]).to_pydict()
        for task, demo, layout in zip(table["task"], table["demo"], table["layout"], strict=True):
            layouts[task, demo] = np.asarray(layout)
    return layouts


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


def test_the_scene_column_holds_the_positions_the_expert_saw(demo_folder, bridge_envs):
    scene = read_frames(demo_folder).scene  # (N, 3, 3): end effector, source (carrot), target (plate), base frame
    home = bridge_envs["carrot"].reset(0, seed=0).ee_pose[:3]
    np.testing.assert_allclose(scene[0, 0], home, atol=1e-4)  # every episode starts at the robot's home pose
    assert np.ptp(scene[:, 0], axis=0).max() > 0.05  # the gripper travels
    assert np.ptp(scene[:, 2], axis=0).max() < 0.01  # the plate stays
    assert np.linalg.norm(scene[-1, 1, :2] - scene[-1, 2, :2]) < 0.08  # the carrot ends on the plate
    grasped = np.flatnonzero(read_frames(demo_folder).actions[:, 6] == 0)[-1]  # the last frame it is held
    assert np.linalg.norm(scene[grasped, 1] - scene[grasped, 0]) < 0.06  # ... near the gripper


def test_a_folder_of_the_older_format_is_refused_with_a_hint(demo_folder, tmp_path):
    old = tmp_path / "old"
    old.mkdir()
    meta = json.loads((demo_folder / META_FILE).read_text())
    (old / META_FILE).write_text(json.dumps({**meta, "format": "simpler_scale demonstrations v1"}))
    (old / STATISTICS_FILE).write_text((demo_folder / STATISTICS_FILE).read_text())
    with pytest.raises(DatasetError, match=r"older simpler_scale .* remake it"):
        read_frames(old)
    with pytest.raises(DatasetError, match="older simpler_scale"):
        check_resumable(old, SETTINGS)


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


def test_the_command_refuses_bad_settings_in_one_line(tmp_path, demo_folder, capsys):
    result = subprocess.run([sys.executable, "-m", "simpler_scale.demos", "--out", str(demo_folder),
                             "--tasks", "carrot", "--episodes", "1", "--noise", "0.1"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.splitlines()[-1].startswith("error: ") and "noise" in result.stderr.splitlines()[-1]
    code, stderr = refusal(demos_main, ["--out", str(tmp_path / "d"), "--tasks", "teapot"], capsys)
    assert code == 2 and stderr.startswith("error: unknown task 'teapot'") and "\n" not in stderr
    code, stderr = refusal(demos_main, ["--out", str(tmp_path / "d"), "--tasks", "carrot", "--driver", "tiny"], capsys)
    assert code == 2 and stderr.startswith("error: ") and "pass --image-size 224" in stderr and "\n" not in stderr
    assert not (tmp_path / "d").exists()  # refused before any folder or env is made


def test_a_shipped_drivers_name_wins_over_a_same_named_folder(tmp_path, monkeypatch):
    """As for ``--checkpoint``: the settings record the shipped folder, not a folder of that name in the cwd."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "imitation-carrot").mkdir()
    assert checked_driver("imitation-carrot", 112) == str(shipped_folder("imitation-carrot").resolve())
    assert checked_driver(str(shipped_folder("imitation-carrot")), 112) == str(shipped_folder("imitation-carrot"))


class RecordedDriver:
    """The shipped imitation checkpoint as the driver, its every action kept to compare with the rows."""

    def __init__(self):
        self.policy, self.actions = driver_policy("imitation-carrot"), []

    def reset(self):
        self.policy.reset()
        self.actions.clear()

    def act_batch(self, observations):
        step = self.policy.act_batch(observations)
        self.actions.append(step.actions[0])
        return step


def test_a_driver_acts_first_and_the_expert_labels_its_states_then_takes_over(bridge_envs, demo_folder):
    settings = DemoSettings(**{**SETTINGS.__dict__, "seed": 1, "driver": "imitation-carrot", "driver_steps": 12})
    driver = RecordedDriver()
    rows = play_demo(bridge_envs["carrot"], "carrot", 0, settings, driver)
    assert rows is not None  # the expert recovered from where the policy left the arm
    turn = len(driver.actions)
    assert 1 <= turn <= 12 and len(rows) > turn
    executed = np.array([row["executed"] for row in rows])
    np.testing.assert_allclose(executed[:turn], np.array(driver.actions, np.float32))  # the policy's own actions ...
    labels = np.array([row["action"] for row in rows[:turn]])
    assert np.abs(executed[:turn, :3] - labels[:, :3]).max() > 0.005  # ... not the expert's, which label them
    replay = play_demo(bridge_envs["carrot"], "carrot", 0, settings, driver)
    assert [row["executed"] for row in replay] == [row["executed"] for row in rows]  # greedy: the same data again
    with pytest.raises(DatasetError, match="driver"):  # a folder made without one is not extended with one
        check_resumable(demo_folder, settings)
