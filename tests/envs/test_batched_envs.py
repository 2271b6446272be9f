"""Batched envs: worker processes give the in-process env's observations; the GPU sim path (CUDA only)."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.sim


def test_worker_processes_give_the_in_process_observations(bridge_envs):
    from envs import make_batched_env

    env = bridge_envs["carrot"]
    expected = [env.reset(episode_id=e, seed=0) for e in (1, 2)]
    action = np.array([0.01, 0.0, -0.01, 0.0, 0.0, 0.05, 1.0])
    stepped = []
    for episode_id in (1, 2):
        env.reset(episode_id=episode_id, seed=0)
        stepped.append(env.step(action))
    envs = make_batched_env("carrot", 2, max_steps=2)  # shorter episodes: the batch and each slot's env agree
    try:
        assert envs.size == 2 and envs.task.max_steps == 2
        observations = envs.reset([(1, 0), (2, 0)])
        after, infos = envs.step(np.stack([action, action]))
        envs.step(np.stack([action, action]))
        with pytest.raises(RuntimeError, match="already ran its 2 steps"):  # the slot's own refusal, passed on
            envs.step(np.stack([action, action]))
    finally:
        envs.close()
    for got, want in zip(observations, expected, strict=True):
        assert np.array_equal(got.image, want.image) and np.allclose(got.state, want.state)
        assert got.extras["episode_id"] == want.extras["episode_id"]
    for got, (want, info) in zip(zip(after, infos, strict=True), stepped, strict=True):
        assert np.array_equal(got[0].image, want.image) and got[1] == info


def test_gpu_sim_batches_episodes_in_one_maniskill_env():
    torch = pytest.importorskip("torch")
    if not torch.cuda.is_available():
        pytest.skip("the GPU sim needs CUDA")
    from envs import make_batched_env

    envs = make_batched_env("carrot", 3, sim_backend="gpu", render_backend="gpu")
    try:
        observations = envs.reset([(0, 0), (5, 0)])  # a short last batch: the third sub-env idles
        assert [o.extras["episode_id"] for o in observations] == [0, 5]
        assert not np.array_equal(observations[0].extras["source_pose"], observations[1].extras["source_pose"])
        for _ in range(envs.task.max_steps):
            observations, infos = envs.step(np.zeros((2, 7)))
        assert len(observations) == len(infos) == 2 and infos[0].elapsed_steps == envs.task.max_steps
        assert all(o.image.shape == (480, 640, 3) for o in observations)
        with pytest.raises(RuntimeError, match="already ran"):
            envs.step(np.zeros((2, 7)))
    finally:
        envs.close()
