"""Ray and GPUs without a GPU (issue 18): a local cluster with fake GPUs (``ray.init(num_gpus=2)`` on a GPU-less
machine gives each ``num_gpus=1`` actor its own ``CUDA_VISIBLE_DEVICES``), an actor it cannot place, a stalled one."""

from __future__ import annotations

import os
import time
from types import SimpleNamespace

import pytest

from simpler_scale.evaluation.executors import ClusterResourceError, ExecutorError, execute_jobs
from simpler_scale.evaluation.executors.queue import Progress
from simpler_scale.evaluation.exits import EXIT_USAGE, run_command

ray = pytest.importorskip("ray")
from simpler_scale.evaluation.executors.ray import RayExecutor, actor_device  # noqa: E402  (after the skip)


@pytest.fixture(scope="module")
def two_gpus():
    ray.init(num_cpus=2, num_gpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_more_gpu_workers_than_cluster_gpus_are_refused_before_any_actor(two_gpus):
    executor = RayExecutor(workers=3, batch_size=1, gpus_per_worker=1)
    with pytest.raises(ClusterResourceError, match=r"--workers 3 .* needs 3 GPU\(s\).* has 2: use --workers 2"):
        executor.run([], [object()], Progress(1, enabled=False, description="episodes"))
    assert executor.slots == [] and ray.is_initialized()  # the cluster the caller started stays up
    RayExecutor(workers=2, batch_size=1, gpus_per_worker=1).check_cluster()
    RayExecutor(workers=5, batch_size=1, gpus_per_worker=0).check_cluster()

    def refused() -> int:
        raise ClusterResourceError("--workers 3 ...")

    assert run_command(refused) == EXIT_USAGE  # a user's mistake: exit code 2, one line


def test_an_actor_the_cluster_cannot_place_fails_within_its_bound(two_gpus):
    executor = RayExecutor(workers=1, batch_size=1, gpus_per_worker=3, start_timeout=2)
    started = time.monotonic()
    with pytest.raises(ExecutorError, match=r"did not start within 2 s \(SIMPLER_RAY_START_TIMEOUT\)"):
        executor._start_actor()
    assert time.monotonic() - started < 30


@ray.remote
def _sleep(seconds: float) -> None:
    time.sleep(seconds)


def test_a_stalled_run_fails_within_its_bound_naming_what_it_played(two_gpus):
    executor = RayExecutor(workers=1, batch_size=1, stall_timeout=1)
    item = SimpleNamespace(describe=lambda jobs: "run-a: carrot episode 3 seed 0")
    with pytest.raises(ExecutorError, match=r"no work item finished in 1 s .*carrot episode 3 seed 0"):
        executor._next_finished({_sleep.remote(60): (None, item)}, [])


@ray.remote(num_gpus=1)
def _device_in_gpu_actor(device: str) -> tuple[str, str]:
    return os.environ["CUDA_VISIBLE_DEVICES"], actor_device(device)


@ray.remote(num_gpus=0)
def _device_in_cpu_actor(device: str) -> str:
    return actor_device(device)


def test_cuda_n_is_the_actors_own_gpu(two_gpus):
    visible, device = ray.get(_device_in_gpu_actor.remote("cuda:1"), timeout=120)
    assert visible in {"0", "1"} and device == "cuda"
    assert ray.get(_device_in_cpu_actor.remote("cpu"), timeout=120) == "cpu"


def test_gpu_env_backends_ask_each_worker_for_a_gpu(monkeypatch):
    asked = {}

    class Recorder:
        def __init__(self, **settings):
            asked.update(settings)

        def run(self, jobs, items, progress):
            return 0

    monkeypatch.setattr("simpler_scale.evaluation.executors.ray.RayExecutor", Recorder)
    monkeypatch.setattr("simpler_scale.evaluation.executors.plan_work", lambda jobs, batch: [SimpleNamespace(specs=())])
    job = SimpleNamespace(config={"device": "cpu", "env": {"sim_backend": "gpu", "render_backend": "gpu"}},
                          specs=[], pending=lambda: [])
    execute_jobs([job], executor="ray", progress=False)
    assert asked["gpus_per_worker"] == 1
    job.config = {"device": "cpu", "env": {"sim_backend": "cpu", "render_backend": "cpu"}}
    execute_jobs([job], executor="ray", progress=False)
    assert asked["gpus_per_worker"] == 0
