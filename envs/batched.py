"""B episodes of one task stepped in lock-step behind one interface (the evaluation worker's env side).

Every Bridge episode runs to the task's step limit, so the episodes of a batch start and end together.
``make_batched_env`` picks the implementation:
- one slot: ``SerialEnvs`` in this process (a subprocess would only add pickling and a second ManiSkill import);
- CPU sim, B > 1: ``ProcessEnvs``, one ``BridgeEnv`` per worker process (ManiSkill's CPU backend has one env per
  instance), stepped in parallel; observations come back pickled through a pipe (a 480×640 frame is ~1 ms);
- GPU sim: ``ManiSkillBatchedEnv``, ManiSkill's own ``num_envs=B`` env with one episode id per sub-env.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import time
import traceback
from collections.abc import Sequence

import numpy as np
import torch

from envs.bridge import BridgeEnv, StepInfo, make_env
from envs.frames import axis_angle_to_controller_euler
from envs.gpu_sim import fixed_settle, on_target, world_half_extents
from envs.tasks import Task, get_task
from simpler_scale.core.errors import RunFailure
from simpler_scale.core.types import Observation


class SerialEnvs:
    """``size`` BridgeEnvs in this process, stepped one after the other."""

    def __init__(self, task: Task, size: int, **settings):
        self.task = task
        self.envs: list[BridgeEnv] = []
        try:
            for _ in range(size):
                self.envs.append(make_env(task, **settings))
        except BaseException:
            self.close()
            raise

    @property
    def size(self) -> int:
        return len(self.envs)

    def reset(self, episodes: Sequence[tuple[int, int]]) -> list[Observation]:
        """Resets the first ``len(episodes)`` slots to (episode_id, seed); the rest stay idle."""
        _check_count(len(episodes), self.size)
        return [env.reset(episode_id=episode_id, seed=seed)
                for env, (episode_id, seed) in zip(self.envs, episodes, strict=False)]

    def step(self, actions: np.ndarray) -> tuple[list[Observation], list[StepInfo]]:
        """Applies one (7,) action per reset slot, in slot order."""
        results = [env.step(action) for env, action in zip(self.envs, actions, strict=False)]
        return [obs for obs, _ in results], [info for _, info in results]

    def sim_seconds(self) -> list[float]:
        """Each slot's wall time in reset + steps since its last reset."""
        return [env.sim_seconds for env in self.envs]

    def close(self) -> None:
        for env in self.envs:
            env.close()
        self.envs = []


WORKER_THREADS = ("LP_NUM_THREADS", "OMP_NUM_THREADS")
"""One thread each for lavapipe's rasteriser and torch in a worker process: B workers already use every core, and a
renderer per worker that spreads over all of them made B = 4 on 2 cores no faster than one env in process (measured:
4 workers 61.7 vs 24.7 ms per episode-step). A variable the user set is left alone."""


class EnvWorkerError(RunFailure, RuntimeError):
    """A worker process failed or died; the message names the episode it was playing."""


def _serve(connection, task_name: str, settings: dict) -> None:
    """A worker process: one BridgeEnv, driven by ("reset", (episode_id, seed)) / ("step", action) / ("close",)."""
    env = None
    for variable in WORKER_THREADS:  # before the renderer and torch start their thread pools
        os.environ.setdefault(variable, "1")
    try:
        env = make_env(task_name, **settings)
        connection.send(("ok", None))
        while True:
            command, *args = connection.recv()
            if command == "close":
                break
            if command == "reset":
                episode_id, seed = args[0]
                connection.send(("ok", (env.reset(episode_id=episode_id, seed=seed), env.sim_seconds)))
            else:
                observation, info = env.step(args[0])
                connection.send(("ok", (observation, info, env.sim_seconds)))
    except (EOFError, KeyboardInterrupt):
        pass
    except BaseException:  # reported to the parent, which names the episode
        connection.send(("error", traceback.format_exc()))
    finally:
        if env is not None:
            env.close()
        connection.close()


class ProcessEnvs:
    """``size`` BridgeEnvs, one per worker process (spawned: no simulator state is forked), stepped in parallel."""

    def __init__(self, task: Task, size: int, **settings):
        self.task = task
        context = multiprocessing.get_context("spawn")
        self._connections, self._processes = [], []
        self._episodes: list[tuple[int, int] | None] = [None] * size
        self._sim_seconds = [0.0] * size
        try:
            for slot in range(size):
                parent, child = context.Pipe()
                process = context.Process(target=_serve, args=(child, task.name, settings), daemon=True,
                                          name=f"env-{task.name}-{slot}")
                process.start()
                child.close()
                self._connections.append(parent)
                self._processes.append(process)
            self._gather(range(size), "start")
        except BaseException:
            self.close()
            raise

    @property
    def size(self) -> int:
        return len(self._connections)

    def _gather(self, slots, doing: str) -> list:
        results = []
        for slot in slots:
            try:
                status, payload = self._connections[slot].recv()
            except (EOFError, ConnectionError, OSError):
                self._processes[slot].join(timeout=5)
                status, payload = "died", f"exit code {self._processes[slot].exitcode}"
            if status != "ok":
                episode = self._episodes[slot]
                what = (f"{self.task.name} episode {episode[0]} seed {episode[1]}" if episode is not None
                        else f"{self.task.name}")
                raise EnvWorkerError(f"the env worker process of {what} (slot {slot}) {status} during {doing}: "
                                     f"{payload.strip()}")
            results.append(payload)
        return results

    def reset(self, episodes: Sequence[tuple[int, int]]) -> list[Observation]:
        _check_count(len(episodes), self.size)
        self._episodes = [*map(tuple, episodes), *[None] * (self.size - len(episodes))]
        for slot, episode in enumerate(episodes):
            self._connections[slot].send(("reset", tuple(episode)))
        results = self._gather(range(len(episodes)), "reset")
        self._sim_seconds = [seconds for _, seconds in results]
        return [observation for observation, _ in results]

    def step(self, actions: np.ndarray) -> tuple[list[Observation], list[StepInfo]]:
        actions = np.asarray(actions, dtype=np.float64)
        for slot, action in enumerate(actions):
            self._connections[slot].send(("step", action))
        results = self._gather(range(len(actions)), "step")
        self._sim_seconds[:len(results)] = [seconds for *_, seconds in results]
        return [observation for observation, _, _ in results], [info for _, info, _ in results]

    def sim_seconds(self) -> list[float]:
        return list(self._sim_seconds)

    def close(self) -> None:
        for connection in self._connections:
            with contextlib.suppress(BrokenPipeError, OSError):
                connection.send(("close",))
        for process in self._processes:
            process.join(timeout=30)
            if process.is_alive():
                process.kill()
                process.join()
        for connection in self._connections:
            connection.close()
        self._connections, self._processes = [], []


class ManiSkillBatchedEnv:
    """ManiSkill's own ``num_envs=size`` Bridge env on the GPU sim, one episode id per sub-env (as SimplerEnv's
    ManiSkill3 evaluation batches). CPU and GPU physics differ (the GPU's IK takes one Levenberg–Marquardt step per
    action), so its rows are another benchmark than the CPU sim's. Each sub-env starts and is judged as if alone: the
    settle after a reset is fixed and success uses its own bounding boxes (``envs.gpu_sim``). Idle sub-envs (a last
    batch smaller than ``size``) replay the first episode and get zero actions."""

    def __init__(self, task: Task, size: int, **settings):
        self.task = task
        self._size = size
        self.env = make_env(task, **settings, num_envs=size)
        maniskill = self.env.unwrapped
        maniskill._settle = fixed_settle(maniskill._settle)  # _initialize_episode calls it through the instance
        self._count = 0
        self._sim_seconds = 0.0

    @property
    def size(self) -> int:
        return self._size

    def reset(self, episodes: Sequence[tuple[int, int]]) -> list[Observation]:
        _check_count(len(episodes), self.size)
        padded = [*episodes, *[episodes[0]] * (self.size - len(episodes))]
        for episode_id, _ in padded:
            if not 0 <= episode_id < self.task.num_setups:
                raise ValueError(f"episode_id must be in 0..{self.task.num_setups - 1} for {self.task.name!r}")
        env = self.env
        started = time.perf_counter()
        env.send_robot_home()
        raw, _ = env._env.reset(seed=[int(seed) for _, seed in padded],
                                options={"episode_id": torch.tensor([int(e) for e, _ in padded])})
        self._count, env.steps_taken = len(episodes), 0
        self._episodes = list(episodes)
        self._instructions = env.unwrapped.get_language_instruction()
        env.read_extents()
        maniskill = env.unwrapped  # no physics step since ManiSkill rotated its boxes: the same orientations
        self._half_boxes = [world_half_extents(maniskill.episode_model_bbox_sizes[name], maniskill.objs[name].pose.q)
                            for name in (maniskill.source_obj_name, maniskill.target_obj_name)]
        observations = self._observations(env.host_state(raw, count=self._count))
        self._sim_seconds = time.perf_counter() - started
        return observations

    def _observations(self, host: dict) -> list[Observation]:
        env, observations = self.env, []
        for index in range(self._count):
            env.episode_id, env.seed = self._episodes[index]
            env.instruction = self._instructions[index]
            observations.append(env._observation(host, index))
        return observations

    def _judge_per_sub_env(self, info: dict) -> None:
        """Replaces ManiSkill's ``src_on_target`` / ``success`` (judged with sub-env 0's boxes) by each sub-env's."""
        env = self.env
        forces = (env.unwrapped.scene.get_pairwise_contact_forces(env._source, env._target)
                  if self.task.needs_contact else None)
        judged = on_target(env._source.pose.p, env._target.pose.p, *self._half_boxes,
                           z_tolerance=self.task.z_tolerance, contact_forces=forces)
        info["src_on_target"] = info["success"] = judged

    def step(self, actions: np.ndarray) -> tuple[list[Observation], list[StepInfo]]:
        env = self.env
        if env.steps_taken >= self.task.max_steps:
            raise RuntimeError(f"the batch already ran its {self.task.max_steps} steps; call reset()")
        actions = np.asarray(actions, dtype=np.float64)
        full = np.zeros((self.size, 7))
        full[: len(actions)] = actions
        controller = np.concatenate([full[:, :3], np.stack([axis_angle_to_controller_euler(a) for a in full[:, 3:6]]),
                                     full[:, 6:]], axis=1)
        started = time.perf_counter()
        raw, _, _, _, info = env._env.step(torch.as_tensor(controller, dtype=torch.float32))
        env.steps_taken += 1
        self._judge_per_sub_env(info)
        host = env.host_state(raw, info, count=self._count)
        observations = self._observations(host)
        self._sim_seconds += time.perf_counter() - started
        return observations, [env._step_info(host, i) for i in range(self._count)]

    def sim_seconds(self) -> list[float]:
        """The batch's wall time, shared equally by its episodes."""
        return [self._sim_seconds / max(self._count, 1)] * self._count

    def close(self) -> None:
        self.env.close()


def _check_count(count: int, size: int) -> None:
    if not 1 <= count <= size:
        raise ValueError(f"a batch holds 1..{size} episodes, got {count}")


def make_batched_env(task: Task | str, size: int, **settings) -> SerialEnvs | ProcessEnvs | ManiSkillBatchedEnv:
    """``size`` lock-step slots of ``task``; ``settings`` are ``make_env``'s (the config's ``env`` section). The
    batch's ``task`` carries the step limit of ``settings["max_steps"]``, as each slot's env does."""
    task = (get_task(task) if isinstance(task, str) else task).limited_to(settings.get("max_steps"))
    if size < 1:
        raise ValueError(f"batch size must be >= 1, got {size}")
    if settings.get("sim_backend", "cpu") != "cpu":
        return ManiSkillBatchedEnv(task, size, **settings)
    if size == 1:
        return SerialEnvs(task, size, **settings)
    return ProcessEnvs(task, size, **settings)
