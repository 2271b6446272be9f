"""Demonstrations by the scripted expert, with injected action noise and the expert's corrective labels.

Each demonstration plays a held-out layout (``envs.layouts.sample_layout``: never near any evaluation setup). At
every step the expert chooses its action from the true state (the **label**); on a random share of the steps the env
executes the label plus Gaussian noise on the translation (DART-style): the states drift off the expert's path, and
the labels say how to get back, so a cloned policy learns to recover from its own errors. (Noise on every step keeps
the arm from ever settling within the expert's reach tolerance: it then never starts its descent.) A demonstration stops ``hold_steps`` after the
first success that held that long (its last frames teach the policy to stay), or at the task's step limit; only
successful ones are kept. Layouts and noise are functions of (seed, task, demo index) alone, so shards can be made
in any order, by any worker, and a resumed run makes exactly the data an uninterrupted one would.

With a ``driver`` checkpoint the data is DAgger-style: the policy acts first, for a drawn number of steps while the
expert is still reaching for the source, and the expert labels the states the policy leads to (its early closings,
its wrong turns); then the expert takes over, as above, from wherever the policy left the arm (lifting, if the
policy's turn ended in a grasp). The policy decodes greedily, so these demonstrations too are functions of (seed,
task, demo index) and the checkpoint.
"""

from __future__ import annotations

import functools
import multiprocessing
import os
from collections.abc import Iterator
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path

import cv2
import numpy as np

from envs.batched import WORKER_THREADS
from envs.layouts import sample_layout
from envs.tasks import TASKS, get_task
from policies.bridge_io import from_env_action
from policies.chunking import ChunkBroker
from policies.scripted.expert import ExpertConfig, ScriptedExpert
from policies.spatialvla import load as load_spatialvla
from simpler_scale.imitation.dataset import (
    FORMAT,
    META_FILE,
    STATISTICS_FILE,
    DatasetError,
    action_statistics,
    encode_image,
    read_actions,
    read_meta,
    shard_path,
    write_json,
    write_shard,
)

TASK_ORDER = tuple(TASKS)
"""A task's index in the seeds of its layouts and noise: fixed, so a task's data never depends on which others run."""


@dataclass(frozen=True)
class DemoSettings:
    """What decides the data (meta.json); a resume must use the same."""

    tasks: tuple[str, ...]
    episodes: int  # demonstrations per task (attempts; failures are dropped)
    noise: float  # translation noise σ as a fraction of the expert's largest step ...
    noise_share: float  # ... on this share of the steps
    image_size: int
    seed: int
    shard_size: int = 10
    hold_steps: int = 6
    driver: str | None = None  # a SpatialVLA checkpoint that acts first (DAgger-style); None: the expert throughout
    driver_steps: int = 20  # the driver's turn: a per-demo draw of 0 … this many steps

    def shards(self) -> list[tuple[str, int]]:
        return [(task, shard) for task in self.tasks for shard in range(-(-self.episodes // self.shard_size))]


def resize(image: np.ndarray, size: int) -> np.ndarray:
    """The camera frame as SpatialVLA's processor sees it (area interpolation to size × size)."""
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)


REACHING = ("approach", "descend")
"""The expert's phases in which a driver keeps control: before the first grasp, where its labels hold for any arm
pose (later phases assume the expert's own grasp). A grasp by the driver ends its turn: the expert lifts from it,
where its approach would open the gripper again."""


def play_demo(env, task_name: str, demo: int, settings: DemoSettings, driver=None) -> list[dict] | None:
    """One noisy expert demonstration on a held-out layout, after ``driver``'s turn (a one-episode ``Policy``) if
    given: its rows, or None if it failed."""
    task = get_task(task_name)
    key = (settings.seed, TASK_ORDER.index(task.name), demo)
    layout = sample_layout(task, env.setup_tables(), np.random.default_rng(key))
    noise = np.random.default_rng((*key, 1))
    driven = 0 if driver is None else int(np.random.default_rng((*key, 2)).integers(0, settings.driver_steps + 1))
    sigma = settings.noise * ExpertConfig().max_translation
    expert = ScriptedExpert()
    observation = env.reset(demo % task.num_setups, settings.seed, layout=layout)
    if driver is not None:
        driver.reset()
    rows, held = [], 0
    placement = np.concatenate([layout.xyz.ravel(), layout.quat.ravel()]).tolist()
    info = None
    for step in range(task.max_steps):
        if driven and info is not None and info.grasping:  # the policy holds the source: the expert carries it on
            expert.continue_grasp(observation)
            driven = 0
        label = expert.act(observation)
        if step < driven and expert.phase in REACHING:
            executed = driver.act_batch([observation]).actions[0]
        else:
            driven = 0  # once the expert has taken over it keeps control
            executed = label.copy()
            executed[:3] += noise.normal(0.0, sigma, 3) * (noise.random() < settings.noise_share)
        rows.append({"task": task.name, "demo": demo, "frame": step, "instruction": observation.instruction,
                     "image": encode_image(resize(observation.image, settings.image_size)),
                     "action": from_env_action(label).astype(np.float32).tolist(),
                     "executed": executed.astype(np.float32).tolist(), "layout": placement,
                     "scene": scene_positions(observation)})
        observation, info = env.step(executed)
        held = held + 1 if info.success else 0
        if held >= settings.hold_steps:
            return rows
    return rows if info.success else None


def scene_positions(observation) -> list[float]:
    """The end effector's, the source's and the target's xyz in the base frame (the expert's privileged view)."""
    extras = observation.extras
    return np.concatenate([observation.ee_pose[:3], extras["source_pose"][:3], extras["target_pose"][:3]]
                          ).astype(np.float32).tolist()


def make_shard(folder: Path, task_name: str, shard: int, settings: DemoSettings, env) -> tuple[int, int]:
    """Plays one shard's demonstrations and writes it; (demos kept, frames)."""
    start = shard * settings.shard_size
    rows, kept = [], 0
    driver = None if settings.driver is None else driver_policy(settings.driver)
    for demo in range(start, min(start + settings.shard_size, settings.episodes)):
        demo_rows = play_demo(env, task_name, demo, settings, driver)
        if demo_rows is not None:
            rows += demo_rows
            kept += 1
    write_shard(shard_path(folder, task_name, shard), rows)
    return kept, len(rows)


@functools.lru_cache(maxsize=1)
def driver_policy(checkpoint: str) -> ChunkBroker:
    """A process's driver, loaded once for all its shards."""
    return ChunkBroker(load_spatialvla(checkpoint, dtype="float32"))


_ENV = {}  # a worker's env, rebuilt when its next shard is of another task


def _work(job: tuple[str, str, int, dict]) -> tuple[str, int, int, int]:
    # deferred: a worker builds ManiSkill only once it knows the task (the parent never imports it)
    from envs.bridge import make_env

    folder, task_name, shard, settings = job
    if _ENV.get("task") != task_name:
        _close_env()
        _ENV.update(task=task_name, env=make_env(task_name))
    settings = DemoSettings(**{**settings, "tasks": tuple(settings["tasks"])})
    kept, frames = make_shard(Path(folder), task_name, shard, settings, _ENV["env"])
    return task_name, shard, kept, frames


def _close_env() -> None:
    if "env" in _ENV:
        _ENV.pop("env").close()
    _ENV.clear()


def pending(folder: Path, settings: DemoSettings) -> list[tuple[str, int]]:
    return [(task, shard) for task, shard in settings.shards() if not shard_path(folder, task, shard).exists()]


def check_resumable(folder: Path, settings: DemoSettings) -> None:
    """A folder started by another command refuses to be mixed with this one's data."""
    if not (Path(folder) / META_FILE).exists():
        return
    later = {field.name: field.default for field in fields(DemoSettings) if field.default is not MISSING}
    recorded = later | read_meta(folder)["settings"]  # a setting added since the folder was made: its default
    recorded["tasks"] = tuple(recorded["tasks"])
    if recorded != asdict(settings):
        changed = sorted(key for key in recorded if recorded[key] != asdict(settings).get(key))
        raise DatasetError(f"{folder} holds demonstrations made with other settings ({', '.join(changed)} differ); "
                           f"use another --out or the same settings")


def generate(folder: Path, settings: DemoSettings, workers: int) -> Iterator[tuple[str, int, int, int]]:
    """Makes the missing shards with ``workers`` processes, yielding (task, shard, demos kept, frames) as each is
    written; then computes the statistics. Call ``check_resumable`` first."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / META_FILE, {"settings": asdict(settings), "tasks": list(settings.tasks),
                                    "format": FORMAT})
    jobs = [(str(folder), task, shard, asdict(settings)) for task, shard in pending(folder, settings)]
    for name in WORKER_THREADS:
        os.environ.setdefault(name, "1")
    if jobs:
        if workers == 1:  # in this process (tests, a debugger)
            try:
                yield from map(_work, jobs)
            finally:
                _close_env()
        else:
            with multiprocessing.get_context("spawn").Pool(workers) as pool:
                yield from pool.imap_unordered(_work, jobs)
    finish(folder)


def finish(folder: Path) -> dict:
    """statistics.json from every frame's action (written last: its presence marks the dataset complete)."""
    actions = read_actions(folder)
    if not len(actions):
        raise DatasetError(f"no demonstration in {folder} succeeded; nothing to learn from")
    statistics = action_statistics(actions)
    write_json(folder / STATISTICS_FILE, {"action": statistics})
    return statistics
