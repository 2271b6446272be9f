"""The Bridge envs against the real ManiSkill3 simulator: episode selection, success detection, action frame, gripper
sign, observations, assets and the Vulkan error. Pure helpers (registry, frames, asset order) are tested first."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from transforms3d.axangles import axangle2mat, mat2axangle
from transforms3d.euler import euler2mat
from transforms3d.quaternions import quat2mat

from envs import TASKS, StepInfo, UnknownTaskError, get_task, make_env, parse_episodes
from envs.assets import REQUIRED_FILES, AssetsNotFoundError, identify, missing_files, resolve_asset_dir
from envs.frames import (
    DEFAULT_ROT,
    axis_angle_to_controller_euler,
    bridge_rpy,
    bridge_state,
    gripper_opening,
    pose_in_frame,
)
from envs.vulkan import VulkanUnavailableError, explained_render_failures, install_hint
from tests.conftest import REPO, shared_path
from tests.evaluation.commands import assert_refuses_an_asset_dir_without_the_assets

HOLD_OPEN = np.array([0, 0, 0, 0, 0, 0, 1.0])


# ---- registry and episode selection ---------------------------------------------------------------------------
def test_tasks_by_short_name_and_env_id():
    assert [t.name for t in TASKS.values()] == ["spoon", "carrot", "cube", "eggplant"]
    carrot = get_task("carrot")
    assert get_task("PutCarrotOnPlateInScene-v1") is carrot
    assert (carrot.max_steps, carrot.num_setups) == (60, 24)
    assert (get_task("eggplant").max_steps, get_task("eggplant").num_setups) == (120, 64)


def test_unknown_task_lists_valid_names():
    with pytest.raises(UnknownTaskError) as error:
        get_task("banana")
    assert isinstance(error.value, ValueError)
    for task in TASKS.values():
        assert task.name in str(error.value) and task.env_id in str(error.value)


def test_parse_episodes():
    eggplant = get_task("eggplant")
    assert parse_episodes("0:24", get_task("carrot")) == list(range(24))
    assert parse_episodes("5,19", eggplant) == [5, 19]
    assert parse_episodes("all", eggplant) == list(range(64))
    assert parse_episodes("60:", eggplant) == [60, 61, 62, 63]
    for bad in ("", "abc", "0:30", "-1", "3,3", "24"):
        with pytest.raises(ValueError):
            parse_episodes(bad, get_task("spoon"))


# ---- frames (pure) --------------------------------------------------------------------------------------------
def test_top_down_gripper_reads_zero_rpy_and_yaw_turns_read_as_yaw():
    assert np.allclose(bridge_rpy(_quat(DEFAULT_ROT)), 0, atol=1e-9)
    turned = euler2mat(0, 0, 0.4) @ DEFAULT_ROT
    assert np.allclose(bridge_rpy(_quat(turned)), [0, 0, 0.4], atol=1e-9)
    state = bridge_state(np.r_[0.1, 0.2, 0.3, _quat(turned)], 0.7)
    assert np.allclose(state, [0.1, 0.2, 0.3, 0, 0, 0.4, 0, 0.7], atol=1e-9)


def test_axis_angle_becomes_the_controllers_intrinsic_xyz_euler():
    """ManiSkill3's EE controller builds R = Rx(e0)·Ry(e1)·Rz(e2) from the three numbers it gets."""
    def rx(a): return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    def ry(a): return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    def rz(a): return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    for rotvec in ([0.2, 0.2, 0.2], [0.3, -0.25, 0.1], [0, 0, -1.2], [0, 0, 0]):
        e = axis_angle_to_controller_euler(np.array(rotvec))
        angle = np.linalg.norm(rotvec)
        expected = axangle2mat(np.array(rotvec) / angle, angle) if angle else np.eye(3)
        assert np.allclose(rx(e[0]) @ ry(e[1]) @ rz(e[2]), expected, atol=1e-9)


def test_pose_in_base_of_a_base_turned_half_a_turn():
    base = np.array([0.147, 0.028, 0.87, 0, 0, 0, 1.0])  # the Bridge robot's base pose in the world
    point = pose_in_frame(base, np.array([0.047, 0.028, 0.97, 1, 0, 0, 0]))
    assert np.allclose(point[:3], [0.1, 0, 0.1], atol=1e-9)  # world −x is base +x


def test_gripper_opening_spans_the_finger_limits():
    lower, upper = np.array([0.015, 0.015]), np.array([0.037, 0.037])
    assert gripper_opening(upper, lower, upper) == 1.0
    assert gripper_opening(lower, lower, upper) == 0.0
    assert gripper_opening(np.array([0.026, 0.026]), lower, upper) == pytest.approx(0.5)


# ---- assets and Vulkan (pure) ---------------------------------------------------------------------------------
def _fake_asset_dir(root: Path, complete: bool = True) -> Path:
    for name in REQUIRED_FILES[: None if complete else 3]:
        (root / "data" / name).parent.mkdir(parents=True, exist_ok=True)
        (root / "data" / name).touch()
    for model_dir in (root / "data/tasks/bridge_v2_real2sim_dataset/custom/models").glob("*"):
        (model_dir / "textured.obj").touch()
    return root


def test_asset_resolution_order(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("SIMPLER_SHARED", str(tmp_path / "shared"))
    explicit = _fake_asset_dir(tmp_path / "explicit")
    shared = _fake_asset_dir(tmp_path / "shared" / "maniskill-assets")
    monkeypatch.setenv("MS_ASSET_DIR", str(explicit))
    assert resolve_asset_dir(allow_download=False).path == explicit.resolve()
    monkeypatch.delenv("MS_ASSET_DIR")
    assert resolve_asset_dir(allow_download=False).path == shared.resolve()


@pytest.mark.parametrize("kind", ["empty", "partial"])
def test_an_explicit_asset_dir_without_the_assets_is_an_error_not_a_fallback(tmp_path, monkeypatch, kind):
    monkeypatch.setenv("SIMPLER_SHARED", str(tmp_path / "shared"))
    _fake_asset_dir(tmp_path / "shared" / "maniskill-assets")  # a complete copy it must not fall back to
    named = tmp_path / kind
    named.mkdir()
    if kind == "partial":
        _fake_asset_dir(named, complete=False)
    monkeypatch.setenv("MS_ASSET_DIR", str(named))
    with pytest.raises(AssetsNotFoundError, match=rf"MS_ASSET_DIR={named} lacks \d+ of the Bridge asset files"):
        resolve_asset_dir(allow_download=False)


def test_the_recorded_asset_source_identifies_the_copy_not_how_it_was_found(tmp_path, monkeypatch):
    """The same files give the same label whether MS_ASSET_DIR names them or the search finds them; the offline
    copy is labelled a stand-in, a copy with other stage files official, and any changed file changes the label."""
    shared = shared_path("maniskill-assets")
    monkeypatch.setenv("SIMPLER_SHARED", str(shared.parent))
    monkeypatch.delenv("MS_ASSET_DIR", raising=False)
    found = resolve_asset_dir(allow_download=False)
    monkeypatch.setenv("MS_ASSET_DIR", str(shared))
    named = resolve_asset_dir(allow_download=False)
    assert found == named and found.kind == "stand-in"
    assert found.source == f"stand-in sha256:{found.fingerprint} {shared.resolve()}" and len(found.fingerprint) == 16
    copy = tmp_path / "official"
    shutil.copytree(shared / "data", copy / "data")
    stages = copy / "data/tasks/bridge_v2_real2sim_dataset/stages"
    for stage in stages.glob("*.glb"):
        stage.write_bytes(b"glTF another table")
    eggplant = copy / "data/tasks/bridge_v2_real2sim_dataset/custom/models/eggplant"
    (eggplant / "textured.obj").write_text("o eggplant with its own visual mesh\n")
    other = identify(copy)
    assert other.kind == "official" and other.fingerprint != found.fingerprint


def test_missing_assets_name_the_files_and_the_download_command(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("SIMPLER_SHARED", str(tmp_path / "nowhere"))
    monkeypatch.setenv("MS_ASSET_DIR", str(tmp_path / "empty"))
    with pytest.raises(AssetsNotFoundError) as error:
        resolve_asset_dir(allow_download=False)
    message = str(error.value)
    assert "robots/widowx/wx250s.urdf" in message
    assert "mani_skill.utils.download_asset bridge_v2_real2sim -y" in message and "widowx250s -y" in message


def test_render_failures_become_one_clear_error():
    with pytest.raises(VulkanUnavailableError) as error, explained_render_failures():
        raise RuntimeError("failed to find a rendering device")
    assert "mesa-vulkan-drivers" in str(error.value)
    with pytest.raises(KeyError), explained_render_failures():
        raise KeyError("unrelated")
    assert "-t bookworm-backports" in install_hint("bookworm")
    assert "backports" not in install_hint("trixie")


# ---- the real simulator ---------------------------------------------------------------------------------------
def _initial_poses(env, episode_id, seed):
    extras = env.reset(episode_id=episode_id, seed=seed).extras
    return np.concatenate([extras["source_pose"], extras["target_pose"]])


@pytest.mark.sim
def test_same_episode_and_seed_give_identical_layouts(bridge_envs):
    for name in ("carrot", "eggplant"):
        env = bridge_envs[name]
        first = _initial_poses(env, 3, 0)
        env.step(np.array([0.03, 0, -0.03, 0, 0, 0, -1.0]))
        # PhysX keeps contact caches across resets, so the settled sink layout can differ in the 7th digit
        assert np.allclose(_initial_poses(env, 3, 0), first, rtol=0, atol=1e-5)
        # the episode id alone fixes the layout: these tasks draw nothing from the seed (one model scale each)
        assert np.allclose(_initial_poses(env, 3, 7), first, rtol=0, atol=1e-5)


@pytest.mark.sim
def test_a_reset_does_not_depend_on_where_the_last_episode_left_the_arm(bridge_envs):
    """ManiSkill settles the new layout before it moves the robot home: an arm parked where the next episode's
    carrot lands used to fling the carrot away (0.87 m here) and change the first frame."""
    env = bridge_envs["carrot"]
    fresh = env.reset(episode_id=1, seed=0)
    spot = fresh.extras["source_pose"][:3]
    observation = env.reset(episode_id=0, seed=0)
    for _ in range(40):
        observation, _ = env.step(np.r_[np.clip(spot - observation.ee_pose[:3], -0.03, 0.03), 0, 0, 0, 1.0])
    assert np.abs(observation.ee_pose[:3] - spot).max() < 0.01  # the gripper waits where the carrot will appear
    again = env.reset(episode_id=1, seed=0)
    assert np.array_equal(again.image, fresh.image)
    assert np.array_equal(again.extras["source_pose"], fresh.extras["source_pose"])


@pytest.mark.sim
def test_different_episodes_give_different_layouts(bridge_envs):
    for name, episodes in (("spoon", range(6)), ("eggplant", (0, 1, 8, 9))):
        layouts = [_initial_poses(bridge_envs[name], e, 0) for e in episodes]
        for i in range(len(layouts)):
            for j in range(i):
                assert np.abs(layouts[i] - layouts[j]).max() > 0.01, (name, i, j)


@pytest.mark.sim
@pytest.mark.parametrize("name", list(TASKS))
def test_source_teleported_onto_target_succeeds_and_left_alone_fails(bridge_envs, name):
    env = bridge_envs[name]
    env.reset(episode_id=0, seed=0)
    for _ in range(3):
        _, info = env.step(HOLD_OPEN)
    assert isinstance(info, StepInfo) and not info.success and not info.src_on_target

    import torch
    from mani_skill.utils.structs.pose import Pose

    inner = env.unwrapped
    source, target = inner.objs[inner.source_obj_name], inner.objs[inner.target_obj_name]
    lift = (inner.episode_model_bbox_sizes[inner.source_obj_name][2]
            + inner.episode_model_bbox_sizes[inner.target_obj_name][2]) / 2 + 0.005
    source.set_pose(Pose.create_from_pq(p=target.pose.p + torch.tensor([0.0, 0.0, float(lift)]), q=source.pose.q))
    source.set_linear_velocity(torch.zeros(1, 3))
    source.set_angular_velocity(torch.zeros(1, 3))
    for _ in range(4):
        _, info = env.step(HOLD_OPEN)
    assert info.success and info.src_on_target and not info.is_src_obj_grasped


@pytest.mark.sim
def test_plus_x_and_plus_z_actions_move_the_gripper_along_the_base_axes(bridge_envs):
    env = bridge_envs["carrot"]
    world_x = env.unwrapped.agent.robot.links_map["ee_gripper_link"]
    for axis in (0, 2):
        start = env.reset(episode_id=0, seed=0)
        world_start = world_x.pose.p[0].numpy().astype(float)
        action = HOLD_OPEN.copy()
        action[axis] = 0.02
        env.step(action)
        for _ in range(3):
            end, _ = env.step(HOLD_OPEN)
        moved = end.ee_pose[:3] - start.ee_pose[:3]
        expected = np.zeros(3)
        expected[axis] = 0.02
        assert np.allclose(moved, expected, atol=0.004), moved
        world_moved = world_x.pose.p[0].numpy().astype(float) - world_start
        if axis == 0:
            assert world_moved[0] == pytest.approx(-moved[0], abs=1e-3)  # the base is turned 180° in the world


@pytest.mark.sim
def test_rotation_action_is_an_axis_angle_in_the_base_frame(bridge_envs):
    env = bridge_envs["carrot"]
    start = env.reset(episode_id=0, seed=0)
    rotvec = np.array([0.3, -0.25, 0.1])
    env.step(np.r_[0, 0, 0, rotvec, 1.0])
    for _ in range(4):
        end, _ = env.step(HOLD_OPEN)
    axis, angle = mat2axangle(quat2mat(end.ee_pose[3:]) @ quat2mat(start.ee_pose[3:]).T)
    # measured within ~0.005 rad; passing the numbers through as ManiSkill's Euler angles lands ~0.04 rad off
    assert np.allclose(np.asarray(axis) * angle, rotvec, atol=0.012)


@pytest.mark.sim
def test_gripper_minus_one_closes_and_plus_one_opens(bridge_envs):
    env = bridge_envs["cube"]
    observation = env.reset(episode_id=0, seed=0)
    assert observation.gripper_opening == pytest.approx(1.0, abs=0.02)
    for _ in range(3):
        observation, _ = env.step(np.r_[0, 0, 0, 0, 0, 0, -1.0])
    assert observation.gripper_opening < 0.1
    for _ in range(3):
        observation, _ = env.step(HOLD_OPEN)
    assert observation.gripper_opening > 0.9
    assert observation.state[7] == observation.gripper_opening


@pytest.mark.sim
def test_observation_holds_image_instruction_and_bridge_state(bridge_envs):
    for name, env in bridge_envs.items():
        observation = env.reset(episode_id=1, seed=0)
        assert observation.image.shape == (480, 640, 3) and observation.image.dtype == np.uint8
        assert observation.instruction == TASKS[name].instruction
        assert np.allclose(observation.state, bridge_state(observation.ee_pose, observation.gripper_opening))
        assert np.abs(observation.state[3:5]).max() < 0.1  # the start pose is close to top-down
        assert observation.extras["task"] == name and observation.extras["episode_id"] == 1
        assert env.asset_dir == bridge_envs["spoon"].asset_dir  # resolved once per process, label included
        assert env.asset_dir.source.startswith(("stand-in sha256:", "official sha256:"))
        import mani_skill

        assert Path(mani_skill.ASSET_DIR) == env.asset_dir.path / "data"
        assert not missing_files(env.asset_dir.path)


@pytest.mark.sim
def test_each_env_keeps_its_own_background_photo(bridge_envs):
    """ManiSkill 3.0.1 shares the photos between envs; building the sink env must not repaint the flat table."""
    photos = Path(bridge_envs["carrot"].asset_dir.path) / "data/tasks/bridge_v2_real2sim_dataset/real_inpainting"
    for name, photo in (("carrot", "bridge_real_eval_1.png"), ("eggplant", "bridge_sink.png")):
        expected = cv2.resize(cv2.cvtColor(cv2.imread(str(photos / photo)), cv2.COLOR_BGR2RGB), (640, 480))
        image = bridge_envs[name].reset(episode_id=0, seed=0).image
        corner = (slice(0, 30), slice(0, 30))  # wall behind the table: background photo in both scenes
        assert np.array_equal(image[corner], expected[corner]), name


@pytest.mark.sim
def test_bad_arguments_are_refused(bridge_envs):
    env = bridge_envs["spoon"]
    with pytest.raises(ValueError, match=r"0\.\.23"):
        env.reset(episode_id=24, seed=0)
    env.reset(episode_id=0, seed=0)
    with pytest.raises(ValueError, match="7 finite floats"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="sim_backend"):
        make_env("spoon", sim_backend="tpu")


@pytest.mark.sim
@pytest.mark.slow
def test_no_vulkan_device_gives_the_install_command():
    shared_path("maniskill-assets")
    code = ("import envs\n"
            "try:\n    envs.make_env('carrot')\n"
            "except envs.vulkan.VulkanUnavailableError as error:\n    print('CLEAR', error)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO,
                            env=dict(os.environ, VK_ICD_FILENAMES="/nonexistent/icd.json",
                                     PYTHONPATH=str(REPO)))
    assert "CLEAR" in result.stdout and "mesa-vulkan-drivers" in result.stdout, result.stdout + result.stderr


def _quat(rotation: np.ndarray) -> np.ndarray:
    from transforms3d.quaternions import mat2quat

    return mat2quat(rotation)


@pytest.mark.sim
def test_maniskill_warnings_go_through_logging_without_colours_and_harmless_ones_are_dropped(bridge_envs, caplog):
    from mani_skill.utils.logging_utils import logger as maniskill_log

    assert not maniskill_log.handlers and maniskill_log.propagate  # no coloured handler of its own any more
    with caplog.at_level("WARNING"):
        maniskill_log.warning("No initial pose set for actor builder of bridge_carrot_generated_modified, …")
        maniskill_log.warning("Mimic targets dictionary is missing for controller config for widowx250s, …")
        maniskill_log.warning("something ManiSkill wants the user to know")
    assert [r.getMessage() for r in caplog.records] == ["something ManiSkill wants the user to know"]
    assert "\x1b[" not in caplog.text


@pytest.mark.sim
def test_the_cli_refuses_an_explicit_asset_dir_without_the_assets(tmp_path):
    assert_refuses_an_asset_dir_without_the_assets("simpler_scale.run", "--policy", "scripted", "--tasks", "carrot",
                                                   "--episodes", "0", "--out", str(tmp_path / "run"),
                                                   "--no-progress", empty=tmp_path / "empty")
