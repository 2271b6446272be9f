"""The GPU sim's per-sub-env judgement, fixed settle and one host copy per step, on CPU tensors (issue 18).

ManiSkill's GPU batch itself needs a GPU (``bench gpu``'s checks 1 and 4 run it); here every piece it is made of
runs on synthetic batches: each sub-env's box equals what the CPU sim's one env computes for that orientation.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from envs import bridge
from envs.batched import ManiSkillBatchedEnv
from envs.bridge import FLAGS, BridgeEnv, to_host
from envs.gpu_sim import LONG_SETTLE_S, fixed_settle, on_target, quaternion_to_matrix, world_half_extents
from envs.tasks import get_task

EGGPLANT_QUATS = torch.tensor([  # ManiSkill 3.0.1's PutEggplantInBasketScene quat_configs (the eggplant's)
    [0.543729, 0.82549, 0.0746101, 0.131747], [0.559342, 0.817133, -0.138906, -0.0116353],
    [0.543029, 0.789388, -0.267736, -0.101503], [-0.40751, -0.532897, 0.652644, 0.352154],
    [-0.157154, 0.235481, 0.75148, -0.595927], [-0.020137, 0.0213848, 0.953791, -0.299033],
    [-0.108854, 0.337692, 0.897378, -0.262348], [0.366114, 0.618434, 0.571457, 0.396152]])
EGGPLANT_SIZE = torch.tensor([0.0783, 0.0374, 0.0380])


def _batch(seed: int = 0) -> torch.Tensor:
    noise = torch.randn(EGGPLANT_QUATS.shape, generator=torch.Generator().manual_seed(seed)) * 0.02
    quats = EGGPLANT_QUATS + noise
    return quats / quats.norm(dim=1, keepdim=True)


def _one_env(size: torch.Tensor, quats: torch.Tensor) -> torch.Tensor:
    """ManiSkill's own expression on a batch of one (the CPU sim): ``(R(q) @ s[..., None])[0, :, 0] / 2``."""
    return (quaternion_to_matrix(quats) @ size.float()[..., None])[0, :, 0] / 2


def test_each_sub_env_gets_the_box_its_one_env_computes():
    quats = _batch()
    halves = world_half_extents(EGGPLANT_SIZE, quats)
    assert halves.shape == (8, 3)
    for b in range(8):
        torch.testing.assert_close(halves[b], _one_env(EGGPLANT_SIZE, quats[b:b + 1]), rtol=0, atol=0)
        if b:  # sub-env 0's box (what ManiSkill's batch uses for all) is wrong for the others
            assert (halves[b] - halves[0]).abs().max() > 1e-3
    assert halves[:, 2].min() < 0 < halves[:, 2].max()  # ManiSkill's signed R·s, not an axis-aligned box
    batched_sizes = EGGPLANT_SIZE.expand(8, 3) * torch.linspace(0.9, 1.1, 8)[:, None]
    torch.testing.assert_close(world_half_extents(batched_sizes, quats)[3],
                               _one_env(batched_sizes[3], quats[3:4]), rtol=0, atol=0)


@pytest.mark.skipif(importlib.util.find_spec("mani_skill") is None, reason="ManiSkill is not installed")
def test_the_rotation_is_maniskills_own():
    """In a subprocess: importing ManiSkill here would fix its asset folder for the other tests."""
    quats = _batch(1)
    code = ("import json, sys, torch; from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix;"
            "print(json.dumps(quaternion_to_matrix(torch.tensor(json.loads(sys.argv[1]))).tolist()))")
    out = subprocess.run([sys.executable, "-c", code, json.dumps(quats.tolist())], capture_output=True, text=True,
                         check=True, timeout=300).stdout
    torch.testing.assert_close(quaternion_to_matrix(quats), torch.tensor(json.loads(out.strip().splitlines()[-1])),
                               rtol=0, atol=0)


def _scalar_on_target(src, tgt, half_src, half_tgt, z_tolerance, force=None) -> bool:
    """ManiSkill's ``_evaluate`` for one env with its (3,) half boxes."""
    offset = src - tgt
    xy = float(torch.linalg.norm(offset[:2])) <= float(torch.linalg.norm(half_tgt[:2])) + 0.003
    z = offset[2] > 0 and offset[2] - half_tgt[2] - half_src[2] <= z_tolerance
    return bool(xy and z and (force is None or float(torch.linalg.norm(force)) > 0.05))


@pytest.mark.parametrize("task", ["carrot", "spoon", "cube", "eggplant"])
def test_on_target_is_the_one_env_rule_per_sub_env(task):
    rule = get_task(task)
    g = torch.Generator().manual_seed(5)
    quats = _batch(2)
    src = torch.rand(8, 3, generator=g) * 0.05 + torch.tensor([0.0, 0.0, 0.01])
    tgt = torch.zeros(8, 3)
    forces = torch.rand(8, 3, generator=g) * 0.06
    half_src, half_tgt = world_half_extents(EGGPLANT_SIZE, quats), world_half_extents(EGGPLANT_SIZE * 2, quats.flip(0))
    judged = on_target(src, tgt, half_src, half_tgt, z_tolerance=rule.z_tolerance,
                       contact_forces=forces if rule.needs_contact else None)
    expected = [_scalar_on_target(src[b], tgt[b], half_src[b], half_tgt[b], rule.z_tolerance,
                                  forces[b] if rule.needs_contact else None) for b in range(8)]
    assert judged.tolist() == expected
    assert 0 < sum(expected) < 8 or task in ("carrot", "cube")  # the synthetic poses exercise both outcomes


def test_the_settle_is_the_same_whatever_the_batch():
    """ManiSkill's rule (settle 6 s more if the batch's velocity norm is high) flips with B: 16 sub-envs at 0.3 mm/s
    each exceed its 1e-3 where one does not. The fixed settle never asks."""
    calls: list[float] = []
    settle = fixed_settle(calls.append)
    settle(0.5)
    settle(LONG_SETTLE_S)  # ManiSkill's batch-decided call: dropped
    assert calls == [0.5, LONG_SETTLE_S]
    velocity = torch.full((16, 3), 0.3e-3 / 3 ** 0.5)
    assert torch.linalg.norm(velocity[:1]) < 1e-3 < torch.linalg.norm(velocity)


# --- one host copy per step, then indexing --------------------------------------------------------------------------

B, H, W = 4, 6, 8


def _pose(batch: int, offset: float) -> SimpleNamespace:
    raw = torch.zeros(batch, 7)
    raw[:, :3] = torch.arange(batch * 3, dtype=torch.float32).reshape(batch, 3) * 0.01 + offset
    raw[:, 3] = 1.0
    return SimpleNamespace(raw_pose=raw, p=raw[:, :3], q=raw[:, 3:])


def _fake_bridge_env() -> BridgeEnv:
    """A BridgeEnv whose ManiSkill side is plain CPU tensors of a batch of B."""
    env = object.__new__(BridgeEnv)
    qpos = torch.linspace(0, 0.037, B * 8).reshape(B, 8)
    robot = SimpleNamespace(pose=_pose(B, 0.1), get_qpos=lambda: qpos)
    unwrapped = SimpleNamespace(agent=SimpleNamespace(robot=robot), consecutive_grasp=torch.tensor([0, 3, 0, 7]),
                                episode_model_bbox_sizes={"src": torch.rand(B, 3), "tgt": torch.tensor([.1, .2, .3])},
                                source_obj_name="src", target_obj_name="tgt")
    env._env = SimpleNamespace(unwrapped=unwrapped)
    env.task, env.episode_id, env.seed, env.steps_taken, env.instruction = get_task("carrot"), 3, 0, 2, "put"
    env._source, env._target = SimpleNamespace(pose=_pose(B, 0.2)), SimpleNamespace(pose=_pose(B, 0.3))
    env._arm = SimpleNamespace(ee_pose=_pose(B, 0.4))
    env._fingers, env._finger_lower, env._finger_upper = slice(-2, None), np.zeros(2), np.full(2, 0.037)
    return env


def _raw_and_info():
    rgb = torch.randint(0, 256, (B, H, W, 3), dtype=torch.uint8)
    raw = {"sensor_data": {"3rd_view_camera": {"rgb": rgb}},
           "agent": {"controller": {"arm": {"target_pose": torch.rand(B, 7)}}}}
    info = {key: torch.tensor([True, False, True, False]).roll(i) for i, key in enumerate(FLAGS)}
    return raw, info


def test_the_host_copy_indexes_each_sub_env_as_its_own_tensors():
    env, (raw, info) = _fake_bridge_env(), _raw_and_info()
    env.read_extents()
    host = env.host_state(raw, info, count=3)
    assert all(len(value) == 3 for value in host.values())  # only the sub-envs that play
    for i in range(3):
        observation, step = env._observation(host, i), env._step_info(host, i)
        np.testing.assert_array_equal(observation.image, raw["sensor_data"]["3rd_view_camera"]["rgb"][i].numpy())
        np.testing.assert_array_equal(observation.extras["ee_target_pose"],
                                      raw["agent"]["controller"]["arm"]["target_pose"][i].double().numpy())
        np.testing.assert_array_equal(observation.extras["source_extents"],
                                      env.unwrapped.episode_model_bbox_sizes["src"][i].double().numpy())
        np.testing.assert_array_equal(observation.extras["target_extents"], torch.tensor([.1, .2, .3]).double().numpy())
        base = env.unwrapped.agent.robot.pose.raw_pose[i].double().numpy()
        np.testing.assert_allclose(observation.extras["source_pose"][:3],
                                   env._source.pose.raw_pose[i, :3].double().numpy() - base[:3])
        assert [getattr(step, key) for key in FLAGS] == [bool(info[key][i]) for key in FLAGS]
        assert step.grasping == bool(env.unwrapped.consecutive_grasp[i] > 0) and step.elapsed_steps == 2


def test_a_gpu_batch_step_copies_to_the_host_once(monkeypatch):
    env, (raw, info) = _fake_bridge_env(), _raw_and_info()
    env.read_extents()
    env.unwrapped.scene = SimpleNamespace(get_pairwise_contact_forces=lambda a, b: torch.ones(B, 3))
    env._env.step = lambda action: (raw, None, None, None, dict(info))
    batched = object.__new__(ManiSkillBatchedEnv)
    batched.task, batched.env, batched._size, batched._count = get_task("carrot"), env, B, 3
    batched._episodes, batched._instructions, batched._sim_seconds = [(0, 0), (1, 0), (2, 0)], ["put"] * B, 0.0
    batched._half_boxes = [world_half_extents(torch.tensor([.1, .1, .1]), env._source.pose.q)] * 2
    copies = []
    monkeypatch.setattr(bridge, "to_host", lambda tensors, count: copies.append(count) or to_host(tensors, count))
    observations, infos = batched.step(np.zeros((3, 7)))
    assert copies == [3] and len(observations) == len(infos) == 3
    judged = on_target(env._source.pose.p, env._target.pose.p, *batched._half_boxes, z_tolerance=0.02,
                       contact_forces=torch.ones(B, 3))
    assert [i.success for i in infos] == [i.src_on_target for i in infos] == judged[:3].tolist()
