"""Layouts: ManiSkill's own setups read back exactly, and demonstration placements held out from all of them."""

from __future__ import annotations

import numpy as np
import pytest

from envs import TASKS
from envs.layouts import HOLD_OUT_RADIUS, SetupTables, sample_layout

pytestmark = pytest.mark.sim


@pytest.mark.parametrize(("task", "episode_id"), [("carrot", 5), ("eggplant", 13)])
def test_a_setup_played_as_a_layout_is_the_episode_itself(bridge_envs, task, episode_id):
    env = bridge_envs[task]
    tables = env.setup_tables()
    by_id = env.reset(episode_id, seed=0)
    by_layout = env.reset(0, seed=0, layout=tables.setup(episode_id))
    np.testing.assert_array_equal(by_layout.image, by_id.image)
    np.testing.assert_allclose(by_layout.extras["source_pose"], by_id.extras["source_pose"], atol=1e-6)  # physx: 1e-7
    restored = env.setup_tables()  # the task's own tables are back after a layout reset
    np.testing.assert_array_equal(restored.xyz, tables.xyz)
    np.testing.assert_array_equal(restored.quat, tables.quat)


@pytest.mark.parametrize("task", list(TASKS))
def test_sampled_layouts_avoid_every_setup_and_stay_in_the_tasks_range(bridge_envs, task):
    tables = bridge_envs[task].setup_tables()
    assert not any(tables.is_held_out(tables.setup(e)) for e in range(TASKS[task].num_setups))  # the check sees them
    rng = np.random.default_rng(0)
    layouts = [sample_layout(TASKS[task], tables, rng) for _ in range(200)]
    source = np.stack([layout.xyz[0] for layout in layouts])
    nearest = np.linalg.norm(source[:, None, :2] - tables.xyz[None, :, 0, :2], axis=2).min(1)
    other = np.stack([layout.xyz[1] for layout in layouts])
    nearest_other = np.linalg.norm(other[:, None, :2] - tables.xyz[None, :, 1, :2], axis=2).min(1)
    assert np.all((nearest >= HOLD_OUT_RADIUS) | (nearest_other >= HOLD_OUT_RADIUS))
    assert np.all(source[:, 2] == tables.xyz[0, 0, 2])  # each object at its own resting height
    spread = source[:, :2].max(0) - source[:, :2].min(0)
    assert np.all(spread > 0.02)  # placements vary, not one point


def test_a_sampled_layout_puts_the_objects_where_it_says(bridge_envs):
    env = bridge_envs["cube"]
    layout = sample_layout(TASKS["cube"], env.setup_tables(), np.random.default_rng(3))
    observation = env.reset(0, seed=0, layout=layout)
    base = env.unwrapped.agent.robot.pose.raw_pose[0, :3].numpy()  # source_pose is in the base frame (yaw π)
    world_xy = base[:2] - observation.extras["source_pose"][:2]
    assert np.linalg.norm(world_xy - layout.xyz[0, :2]) < 0.01
    assert isinstance(env.setup_tables(), SetupTables)
