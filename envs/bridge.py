"""One SIMPLER-WidowX Bridge task in ManiSkill3, behind the plain ``Observation`` / 7-D action interface.

``make_env`` resolves the assets and points ``MS_ASSET_DIR`` at them *before* importing ManiSkill (ManiSkill fixes
its asset folder when ``mani_skill`` is first imported). Frames and conventions: ``envs/frames.py`` and
``envs/README.md``.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from envs.assets import AssetDir, identify, missing_files, resolve_asset_dir
from envs.frames import axis_angle_to_controller_euler, bridge_state, gripper_opening, pose_in_frame
from envs.layouts import Layout, SetupTables
from envs.tasks import Task, get_task
from envs.vulkan import explained_render_failures
from simpler_scale.core.types import Observation

CONTROL_MODE = "arm_pd_ee_target_delta_pose_align2_gripper_pd_joint_pos"
OBS_MODE = "rgb+segmentation"  # the only mode the Bridge envs support; the segmentation drives the green screen
CAMERA = "3rd_view_camera"
BACKENDS = ("cpu", "gpu", "cuda")
FLAGS = ("success", "src_on_target", "is_src_obj_grasped", "consecutive_grasp")
"""ManiSkill's ``info`` flags a ``StepInfo`` reports."""


@dataclass(frozen=True)
class StepInfo:
    """SIMPLER's per-step evaluation, as python bools.

    ``success`` and ``src_on_target`` describe this step. ``is_src_obj_grasped`` and ``consecutive_grasp`` are
    ManiSkill's running episode flags: grasped at any step so far / grasped for >= 5 consecutive steps at some point.
    ``grasping`` is whether the gripper holds the source object at this step. ``elapsed_steps`` counts actions.
    """

    success: bool
    src_on_target: bool
    is_src_obj_grasped: bool
    consecutive_grasp: bool
    grasping: bool
    elapsed_steps: int


class BridgeEnv:
    """A ManiSkill3 Bridge env with SIMPLER's conventions; one per task, reset for each episode.

    ``reset(episode_id, seed)`` always passes the episode id (without it ManiSkill draws the layout at random) and
    ``step`` refuses to go past ``task.max_steps`` (the ManiSkill env does not truncate with our arguments).
    """

    def __init__(self, task: Task, maniskill_env, asset_dir: AssetDir, sim_backend: str, render_backend: str):
        self.task = task
        self.asset_dir = asset_dir
        self.sim_backend = sim_backend
        self.render_backend = render_backend
        self._env = maniskill_env
        self._source = self.unwrapped.objs[self.unwrapped.source_obj_name]
        self._target = self.unwrapped.objs[self.unwrapped.target_obj_name]
        self._arm = self.unwrapped.agent.controller.controllers["arm"]
        self._fingers = slice(-2, None)
        limits = self.unwrapped.agent.robot.get_qlimits()[0, self._fingers].cpu().numpy().astype(np.float64)
        self._finger_lower, self._finger_upper = limits[:, 0], limits[:, 1]
        self.episode_id: int | None = None
        self.seed: int | None = None
        self.steps_taken = 0
        self.sim_seconds = 0.0  # wall time inside reset/step since the last reset (simulation + rendering)
        self.instruction = ""
        robot = self.unwrapped.agent.robot  # ManiSkill's own reset at construction left it at the task's home pose
        self._home_pose = robot.pose.raw_pose.clone()
        self._home_qpos = robot.get_qpos().clone()

    @property
    def unwrapped(self):
        """The ManiSkill env itself (privileged access for tests, the benchmark and demonstrations)."""
        return self._env.unwrapped

    def reset(self, episode_id: int, seed: int = 0, layout: Layout | None = None) -> Observation:
        """Starts episode ``episode_id`` (one of the task's setups), or, with ``layout``, the same task with the
        objects placed there instead (demonstrations; ``episode_id`` is then only the episode's label)."""
        if not isinstance(episode_id, int | np.integer) or not 0 <= episode_id < self.task.num_setups:
            raise ValueError(f"episode_id must be an int in 0..{self.task.num_setups - 1} for task "
                             f"{self.task.name!r}, got {episode_id!r}")
        if not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")

        started = time.perf_counter()
        self.send_robot_home()
        if layout is None:
            raw, _ = self._env.reset(seed=int(seed), options={"episode_id": torch.tensor([int(episode_id)])})
        else:
            raw = self._reset_to(layout, int(seed))
        self.episode_id, self.seed, self.steps_taken = int(episode_id), int(seed), 0
        self.instruction = self.unwrapped.get_language_instruction()[0]
        self.read_extents()
        observation = self._observation(self.host_state(raw))
        self.sim_seconds = time.perf_counter() - started
        return observation

    def setup_tables(self) -> SetupTables:
        """The task's own layout tables (which placement each episode id plays)."""
        return SetupTables.of(self.unwrapped)

    def _reset_to(self, layout: Layout, seed: int) -> dict:
        """ManiSkill's reset with one-row layout tables in place of the task's, restored afterwards."""
        env = self.unwrapped
        tables = env.xyz_configs, env.quat_configs
        env.xyz_configs = torch.as_tensor(layout.xyz[None], dtype=tables[0].dtype, device=tables[0].device)
        env.quat_configs = torch.as_tensor(layout.quat[None], dtype=tables[1].dtype, device=tables[1].device)
        try:
            raw, _ = self._env.reset(seed=seed, options={"episode_id": torch.tensor([0])})
        finally:
            env.xyz_configs, env.quat_configs = tables
        return raw

    def send_robot_home(self) -> None:
        """Puts the robot at its home pose, at rest and driven to stay there, before ManiSkill's reset.

        ManiSkill 3.0.1's Bridge reset lets the new layout's objects settle *before* it moves the robot home, with the
        arm where the previous episode left it and its joints still driven toward the last action's targets; an arm
        in the way changes where the objects come to rest (by millimetres, enough to change the first frame). Homing
        first makes every reset independent of what the env played before, so an episode's row does not depend on
        the order or batch it was played in.
        """
        # deferred: ManiSkill is imported only once an env exists (it must see MS_ASSET_DIR first)
        from mani_skill.utils.structs.pose import Pose

        robot = self.unwrapped.agent.robot
        robot.set_pose(Pose.create(self._home_pose))
        robot.set_qpos(self._home_qpos)
        robot.set_qvel(torch.zeros_like(self._home_qpos))
        robot.set_joint_drive_targets(self._home_qpos, joints=robot.get_active_joints())

    def step(self, action: np.ndarray) -> tuple[Observation, StepInfo]:
        """Applies a 7-D action [Δxyz (m), axis-angle (rad), gripper +1 open / −1 close], base frame."""
        if self.episode_id is None:
            raise RuntimeError("call reset(episode_id, seed) before step()")
        if self.steps_taken >= self.task.max_steps:
            raise RuntimeError(f"episode already ran its {self.task.max_steps} steps (the step limit of "
                               f"{self.task.name!r}); call reset()")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (7,) or not np.all(np.isfinite(action)):
            raise ValueError(f"an action is 7 finite floats [dx, dy, dz, rx, ry, rz, gripper], got {action!r}")
        controller_action = np.concatenate([action[:3], axis_angle_to_controller_euler(action[3:6]), action[6:]])
        started = time.perf_counter()
        raw, _, _, _, info = self._env.step(controller_action.astype(np.float32))
        self.steps_taken += 1
        host = self.host_state(raw, info)
        observation = self._observation(host)
        self.sim_seconds += time.perf_counter() - started
        return observation, self._step_info(host)

    def close(self) -> None:
        self._env.close()

    def __enter__(self) -> BridgeEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def read_extents(self) -> None:
        """The episode's model box sizes, on the host once per reset (ManiSkill may keep them unbatched, (3,))."""
        env = self.unwrapped
        self._extents = {role: env.episode_model_bbox_sizes[name].cpu().numpy().astype(np.float64)
                         for role, name in (("source", env.source_obj_name), ("target", env.target_obj_name))}

    def host_state(self, raw: dict, info: dict | None = None, count: int = 1) -> dict[str, np.ndarray]:
        """The first ``count`` sub-envs' observation (and ``info``) tensors on the host, copied once per step for the
        whole batch (then indexed per sub-env: on the GPU sim, one wait instead of ~14 per sub-env)."""
        env = self.unwrapped
        tensors = {"base": env.agent.robot.pose.raw_pose, "ee": self._arm.ee_pose.raw_pose,
                   "qpos": env.agent.robot.get_qpos()[:, self._fingers], "rgb": raw["sensor_data"][CAMERA]["rgb"],
                   "source": self._source.pose.raw_pose, "target": self._target.pose.raw_pose,
                   "ee_target": raw["agent"]["controller"]["arm"]["target_pose"]}
        if info is not None:
            tensors |= {key: info[key].reshape(-1) for key in FLAGS}
            tensors["grasping"] = env.consecutive_grasp.reshape(-1)
        return to_host(tensors, count)

    def _step_info(self, host: dict[str, np.ndarray], index: int = 0) -> StepInfo:
        """Sub-env ``index``'s flags from ``host_state`` (0 for the CPU backend's single env)."""
        flags = {key: bool(host[key][index]) for key in FLAGS}
        return StepInfo(**flags, grasping=bool(host["grasping"][index] > 0), elapsed_steps=self.steps_taken)

    def _observation(self, host: dict[str, np.ndarray], index: int = 0) -> Observation:
        """Sub-env ``index``'s observation from ``host_state``."""
        base = host["base"][index].astype(np.float64)
        ee_pose = pose_in_frame(base, host["ee"][index].astype(np.float64))
        opening = gripper_opening(host["qpos"][index].astype(np.float64), self._finger_lower, self._finger_upper)
        extras = {
            "task": self.task.name,
            "episode_id": self.episode_id,
            "seed": self.seed,
            "step": self.steps_taken,
            "source_pose": pose_in_frame(base, host["source"][index].astype(np.float64)),
            "target_pose": pose_in_frame(base, host["target"][index].astype(np.float64)),
            "source_extents": _row(self._extents["source"], index),
            "target_extents": _row(self._extents["target"], index),
            "ee_target_pose": host["ee_target"][index].astype(np.float64),
        }
        return Observation(image=host["rgb"][index].astype(np.uint8), instruction=self.instruction, ee_pose=ee_pose,
                           gripper_opening=opening, state=bridge_state(ee_pose, opening), extras=extras)


def to_host(tensors: dict[str, torch.Tensor], count: int) -> dict[str, np.ndarray]:
    """The first ``count`` rows of each tensor as numpy: asynchronous device→host copies, then one wait for all."""
    copies = {key: value[:count].detach().to("cpu", non_blocking=True) for key, value in tensors.items()}
    if any(value.device.type == "cuda" for value in tensors.values()):
        torch.cuda.synchronize()
    return {key: value.numpy() for key, value in copies.items()}


def _row(array: np.ndarray, index: int) -> np.ndarray:
    """Sub-env ``index``'s row of a per-env array (the CPU backend's single env may store it unbatched)."""
    return array[index] if array.ndim > 1 else array


def backend_problem(sim_backend: str, render_backend: str) -> str | None:
    """Why this pair of backends cannot run, or None. ManiSkill's GPU sim hands its poses to the renderer as CUDA
    memory (``RenderSystemGroup.set_cuda_poses``), which the CPU renderer cannot take; it is refused rather than
    rendered on the GPU silently, so the configuration records what ran."""
    if sim_backend != "cpu" and render_backend == "cpu":
        return (f"env.sim_backend = {sim_backend!r} needs a GPU renderer, but env.render_backend = 'cpu' (ManiSkill's "
                f"GPU sim shares its poses with the renderer through CUDA): set env.render_backend=gpu")
    return None


def make_env(task: Task | str, sim_backend: str = "cpu", render_backend: str = "cpu",
             allow_download: bool = True, num_envs: int = 1, max_steps: int | None = None) -> BridgeEnv:
    """Builds the ManiSkill3 env for ``task`` (GPU backends optional, the CPU path is the default). ``num_envs`` > 1
    (GPU sim only) builds ManiSkill's batched env, which ``envs.batched.ManiSkillBatchedEnv`` drives. ``max_steps``
    shortens its episodes below SIMPLER's limit (``Task.limited_to``)."""
    task = (get_task(task) if isinstance(task, str) else task).limited_to(max_steps)
    for name, backend in (("sim_backend", sim_backend), ("render_backend", render_backend)):
        if backend not in BACKENDS:
            raise ValueError(f"{name} must be one of {', '.join(BACKENDS)}, got {backend!r}")
    problem = backend_problem(sim_backend, render_backend)
    if problem:
        raise ValueError(problem)
    asset_dir = maniskill_assets(allow_download=allow_download)
    # gymnasium and ManiSkill load after MS_ASSET_DIR is set: ManiSkill fixes its asset folder on first import
    import gymnasium as gym

    _forget_previous_green_screen()
    with explained_render_failures():
        maniskill_env = gym.make(task.env_id, obs_mode=OBS_MODE, control_mode=CONTROL_MODE,
                                 sim_backend=sim_backend, render_backend=render_backend, num_envs=num_envs)
    _own_green_screen(maniskill_env.unwrapped)
    return BridgeEnv(task, maniskill_env, asset_dir, sim_backend, render_backend)


_ASSETS: AssetDir | None = None


def maniskill_assets(allow_download: bool = True) -> AssetDir:
    """Resolves the assets and imports ManiSkill with them, once per process (ManiSkill fixes its asset folder at
    import, and our own MS_ASSET_DIR must not relabel the source for later envs); the folder ManiSkill uses."""
    global _ASSETS
    if _ASSETS is None:
        _ASSETS = _import_maniskill(resolve_asset_dir(allow_download=allow_download))
    return _ASSETS


HARMLESS_MANISKILL_WARNINGS = (
    "Mimic targets dictionary is missing for controller config",  # WidowX's 2-joint gripper: its guess is right
    "No initial pose set for actor builder of",  # the Bridge scenes place every object at reset
)


class _DropHarmless(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith(HARMLESS_MANISKILL_WARNINGS)


def _route_maniskill_logging() -> None:
    """ManiSkill logs through its own coloured stderr handler, which interleaves ANSI-coloured lines with ours: drop
    the known-harmless warnings and hand the rest to the application's logging (plain text, its handlers)."""
    from mani_skill.utils.logging_utils import logger as maniskill_log  # named "mani_skill " (trailing space)

    maniskill_log.handlers.clear()
    maniskill_log.setLevel(logging.WARNING)
    maniskill_log.propagate = True
    if not any(isinstance(f, _DropHarmless) for f in maniskill_log.filters):
        maniskill_log.addFilter(_DropHarmless())


def _import_maniskill(asset_dir: AssetDir) -> AssetDir:
    """Imports ManiSkill with ``MS_ASSET_DIR`` at ``asset_dir`` (unless already imported); the folder it uses."""
    if "mani_skill" not in sys.modules:
        os.environ["MS_ASSET_DIR"] = str(asset_dir.path)
    import mani_skill  # deferred until MS_ASSET_DIR is set: ManiSkill fixes its asset folder on first import
    import mani_skill.envs  # registers the Bridge envs

    _route_maniskill_logging()

    active = Path(mani_skill.ASSET_DIR).parent
    if active.resolve() == asset_dir.path:
        return asset_dir
    if not missing_files(active):
        return identify(active)
    raise RuntimeError(
        f"mani_skill was imported before make_env with its asset folder at {active}, which lacks the Bridge assets "
        f"(found at {asset_dir.path}). Set MS_ASSET_DIR={asset_dir.path} before anything imports mani_skill."
    )


def _forget_previous_green_screen() -> None:
    """ManiSkill 3.0.1 keeps the green-screen object list in a class attribute that it never empties, so a second
    env in the same process would inherit the first one's segmentation ids; clear it before building a new env."""
    # deferred: ManiSkill is imported only once an env is made (see make_env)
    from mani_skill.envs.tasks.digital_twins.base_env import BaseDigitalTwinEnv

    BaseDigitalTwinEnv._objects_to_remove_from_greenscreen.clear()


def _own_green_screen(env) -> None:
    """ManiSkill 3.0.1 stores the background photos in a dict shared by all its digital-twin envs, so building the
    sink task would repaint the flat-table tasks' background; give each env its own copy."""
    env._rgb_overlay_images = dict(env._rgb_overlay_images)
