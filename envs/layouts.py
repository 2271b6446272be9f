"""Object placements of the Bridge tasks: the evaluation setups, and fresh ones sampled away from them.

ManiSkill's Bridge envs pick a layout from two tables, ``xyz_configs`` (positions of source and target) and
``quat_configs`` (their orientations): episode id e selects position row ``(e mod P·Q) // Q`` and orientation row
``e mod Q``. The tables are plain attributes, so a layout of our own is played by handing the env one-row tables
for one reset (``BridgeEnv.reset(..., layout=)``); everything else (settle, robot pose, evaluation) is ManiSkill's.

Demonstrations sample placements from each task's range: positions uniform over the box the evaluation setups
span (the sink's eggplant over a slightly larger one, its setups being 2 × 4 points a centimetre apart), the
flat-table source turned by a uniform yaw (the evaluation turns it by multiples of 90°), the eggplant in one of
the evaluation's resting orientations (it has no flat face). A sample is **held out by construction**: it is
rejected when both objects lie within ``HOLD_OUT_RADIUS`` of the positions of any of the task's setups (all of
them, not only the 24 evaluated), so no training layout is an evaluation layout, whatever the orientation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from transforms3d.euler import euler2quat

from envs.tasks import Task

HOLD_OUT_RADIUS = 0.02  # m
EGGPLANT_MARGIN = np.array([0.02, 0.02])  # m the eggplant's sampling box extends beyond its setups' on each side
MIN_SEPARATION = 0.9  # flat-table objects start at least this fraction of the closest setup's distance apart
MAX_TRIES = 10_000


@dataclass(frozen=True)
class Layout:
    """Where source and target start: world positions (2, 3) and orientations (2, 4, w x y z), source first."""

    xyz: np.ndarray
    quat: np.ndarray

    def __post_init__(self):
        if np.shape(self.xyz) != (2, 3) or np.shape(self.quat) != (2, 4):
            raise ValueError(f"a layout is xyz (2, 3) and quat (2, 4), got {np.shape(self.xyz)} and "
                             f"{np.shape(self.quat)}")


@dataclass(frozen=True)
class SetupTables:
    """A task's own ``xyz_configs`` (P, 2, 3) and ``quat_configs`` (Q, 2, 4), read from its ManiSkill env."""

    xyz: np.ndarray
    quat: np.ndarray

    @classmethod
    def of(cls, unwrapped_env) -> SetupTables:
        return cls(np.asarray(unwrapped_env.xyz_configs.cpu(), dtype=np.float64),
                   np.asarray(unwrapped_env.quat_configs.cpu(), dtype=np.float64))

    def setup(self, episode_id: int) -> Layout:
        """The layout ManiSkill plays for ``episode_id``."""
        positions, orientations = len(self.xyz), len(self.quat)
        return Layout(self.xyz[(episode_id % (positions * orientations)) // orientations],
                      self.quat[episode_id % orientations])

    def is_held_out(self, layout: Layout) -> bool:
        """True when ``layout`` is not near any setup: some object is ≥ HOLD_OUT_RADIUS from its setup position."""
        distances = np.linalg.norm(self.xyz[:, :, :2] - layout.xyz[None, :, :2], axis=2)  # (P, 2)
        return not bool(np.any(np.all(distances < HOLD_OUT_RADIUS, axis=1)))


def sample_layout(task: Task, tables: SetupTables, rng: np.random.Generator) -> Layout:
    """A placement from ``task``'s range that is held out from all its setups (see the module docstring)."""
    for _ in range(MAX_TRIES):
        layout = _draw(task, tables, rng)
        if tables.is_held_out(layout) and _apart(task, tables, layout):
            return layout
    raise RuntimeError(f"no held-out layout for {task.name!r} in {MAX_TRIES} draws")


def _draw(task: Task, tables: SetupTables, rng: np.random.Generator) -> Layout:
    xyz = tables.xyz[0].copy()
    quat = tables.quat[0].copy()
    if task.scene == "sink":  # the target is an invisible plane in the basket: only the eggplant moves
        low, high = tables.xyz[:, 0, :2].min(0) - EGGPLANT_MARGIN, tables.xyz[:, 0, :2].max(0) + EGGPLANT_MARGIN
        xyz[0, :2] = rng.uniform(low, high)
        quat[0] = tables.quat[rng.integers(len(tables.quat)), 0]
        return Layout(xyz, quat)
    low, high = tables.xyz[:, :, :2].min((0, 1)), tables.xyz[:, :, :2].max((0, 1))
    xyz[:, :2] = rng.uniform(low, high, size=(2, 2))
    quat[0] = euler2quat(0.0, 0.0, rng.uniform(-np.pi, np.pi))
    return Layout(xyz, quat)


def _apart(task: Task, tables: SetupTables, layout: Layout) -> bool:
    """Flat-table objects start nearly as far apart as in the closest setup, so the source never starts on or
    against the target."""
    if task.scene == "sink":
        return True
    closest = np.linalg.norm(tables.xyz[:, 0, :2] - tables.xyz[:, 1, :2], axis=1).min()
    return bool(np.linalg.norm(layout.xyz[0, :2] - layout.xyz[1, :2]) >= MIN_SEPARATION * closest)
