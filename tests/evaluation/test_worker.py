"""The Worker API on the real simulator: EpisodeWorker plays batches, the driver appends rows, rows equal B = 1."""

from __future__ import annotations

import atexit
import functools

import numpy as np
import pytest

from simpler_scale.evaluation.config import config_hash, resolve
from simpler_scale.evaluation.executors.queue import replica_key
from simpler_scale.evaluation.plan import EpisodeSpec, batches
from simpler_scale.evaluation.worker import EpisodeWorker, RunIdentity, policy_settings
from simpler_scale.results.episodes import ROW_COLUMNS
from tests.evaluation.commands import EXPERT_EPISODE, SHORT_EPISODE

IDENTITY = RunIdentity(policy="scripted", checkpoint="privileged", method="greedy", config_hash="test",
                       asset_source="test")


def test_batches_group_one_task_at_most_b_in_plan_order():
    specs = [EpisodeSpec("carrot", i, 0) for i in range(5)] + [EpisodeSpec("spoon", i, 0) for i in range(2)]
    groups = [[s.key for s in group] for group in batches(specs, 2)]
    assert groups == [[("carrot", 0, 0), ("carrot", 1, 0)], [("carrot", 2, 0), ("carrot", 3, 0)],
                      [("carrot", 4, 0)], [("spoon", 0, 0), ("spoon", 1, 0)]]
    with pytest.raises(ValueError, match="batch size must be >= 1"):
        list(batches(specs, 0))


@pytest.mark.sim
def test_worker_returns_rows_and_one_step_record_per_env_step(tmp_path):
    config = {**resolve("scripted"), "checkpoint": None, "method": "greedy"}
    worker = EpisodeWorker(policy_settings(config), config["env"], batch_size=1)
    try:
        [result] = worker.play([EpisodeSpec("carrot", 0, 0)], config=config, identity=IDENTITY, run_dir=tmp_path,
                               record=True)
        with pytest.raises(ValueError, match="specs of one task"):
            worker.play([EpisodeSpec("carrot", 0, 0), EpisodeSpec("spoon", 0, 0)], config=config,
                        identity=IDENTITY, run_dir=tmp_path, record=False)
    finally:
        worker.close()
    row = result.row
    assert set(ROW_COLUMNS) <= set(row) and result.spec == EpisodeSpec("carrot", 0, 0)
    assert [s.step for s in result.steps] == list(range(60)) == list(range(row["steps"]))
    assert all(s.action.shape == (7,) and s.trace is None for s in result.steps)  # the expert calls no model
    assert row["success"] == result.steps[-1].info["success"]
    first = next((s.step for s in result.steps if s.info["success"]), None)
    assert row["first_success_step"] == first
    assert row["success"], "the scripted expert solves carrot episode 0"
    assert [s.info["elapsed_steps"] for s in result.steps] == list(range(1, 61))
    assert (tmp_path / "recordings" / "carrot" / "episode000_seed0.rrd").stat().st_size > 0
    assert np.isfinite(np.stack([s.action for s in result.steps])).all()


# Not outcomes: timings, and the label of how the asset folder was found (a process that set MS_ASSET_DIR itself
# reads it back as "MS_ASSET_DIR"; Ray workers started after that inherit it) — the folder is the same.
TIMING_COLUMNS = ("sim_seconds", "policy_seconds", "record_seconds", "finished_at", "asset_source")
# Means of float32 model outputs: their GEMM rounding differs with the batch's shapes and with the torch thread count
# (one per Ray worker, the cores in a local run), ~1e-8 here. Every other column must be equal.
FLOAT_COLUMNS = ("u_mean", "u_max", "gamma_mean", "p_max_mean")


def assert_same_rows(expected: list[dict], actual: list[dict]) -> None:
    """Rows of the same episodes, in the same order: equal but for timings and the float statistics' rounding."""
    def exact(row: dict) -> dict:
        return {k: v for k, v in row.items() if k not in TIMING_COLUMNS + FLOAT_COLUMNS}

    for want, got in zip(expected, actual, strict=True):
        assert exact(got) == exact(want)
        for key in FLOAT_COLUMNS:
            assert (got[key] is None) == (want[key] is None), (exact(want), key)
            if want[key] is not None:
                assert got[key] == pytest.approx(want[key], abs=1e-4), (exact(want), key)


def assert_rows_equal(sequential, batched):
    assert [alone.spec for alone in sequential] == [together.spec for together in batched]
    assert_same_rows([alone.row for alone in sequential], [together.row for together in batched])
    for alone, together in zip(sequential, batched, strict=True):
        assert [s.trace is None for s in alone.steps] == [s.trace is None for s in together.steps]


_held: dict[str, EpisodeWorker] = {}


def held_worker(config: dict, batch_size: int) -> EpisodeWorker:
    """The worker of ``config``'s replica, envs and ``batch_size``, kept for the next call that needs the same: the
    methods of one backbone share it (loading a policy and starting B env processes cost about an episode), and
    only one worker's env processes are alive at a time."""
    key = repr((replica_key(config), config["env"], batch_size))
    if key not in _held:
        close_held_worker()
        _held[key] = EpisodeWorker(policy_settings(config), config["env"], batch_size=batch_size)
    return _held[key]


def close_held_worker() -> None:
    for worker in _held.values():
        worker.close()
    _held.clear()


atexit.register(close_held_worker)  # when other modules played (tests/results/test_steps.py run alone)


@pytest.fixture(scope="module", autouse=True)
def free_the_held_worker_after_this_module():
    yield
    close_held_worker()


def episode_config(policy: str, method: str) -> dict:
    """The config of a shortened test run of ``policy`` (its tiny model) with ``method``: ``SHORT_EPISODE`` steps, or
    ``EXPERT_EPISODE`` for the scripted expert, whose successes are tested."""
    config = resolve(policy)
    steps = EXPERT_EPISODE if policy == "scripted" else SHORT_EPISODE
    return {**config, "checkpoint": "tiny" if policy != "scripted" else None, "method": method,
            "env": {**config["env"], "max_steps": steps}}


@functools.cache
def play_both_ways(policy: str, method: str, batch_size: int, task: str = "carrot"):
    """The same specs played one at a time and as one batch, by one worker (so both share its envs), with the row
    identity a run of that config writes. Played once per session: tests/results/test_steps.py compares the steps
    of the very runs the rows are compared on here, and tests/evaluation/test_ray_executor.py the Ray executor's
    rows with the one-at-a-time ones. Episodes are shortened (``episode_config``): equal rows need no full episode."""
    config = episode_config(policy, method)
    specs = [EpisodeSpec(task, episode_id, 0) for episode_id in range(batch_size)]
    worker = held_worker(config, batch_size)
    identity = RunIdentity(policy, worker.policy.checkpoint, method, config_hash(config, method, config["checkpoint"]),
                           "test")
    play = dict(config=config, identity=identity, run_dir=None, record=False)
    try:
        sequential = [worker.play([spec], **play)[0] for spec in specs]
        batched = worker.play(specs, **play)
    except BaseException:
        close_held_worker()  # a worker that failed mid-batch is not reused
        raise
    return sequential, batched


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize(("policy", "method", "batch_size"), [
    ("spatialvla", "greedy", 2), ("spatialvla", "scale", 2), ("spatialvla", "sampling", 2),
    ("pi0fast", "greedy", 2), ("pi0fast", "sampling", 2), ("pi0fast", "scale", 4)])
def test_a_batch_gives_the_rows_of_one_at_a_time(policy, method, batch_size):
    """Every (backbone, method) batched; one of them at B = 4 (each played episode costs seconds: B = 4 everywhere
    was most of the suite's time; the scripted expert plays at B = 2 below). Ordered so that consecutive cases share a worker (``held_worker``)."""
    assert_rows_equal(*play_both_ways(policy, method, batch_size=batch_size))


@pytest.mark.sim
@pytest.mark.slow
def test_the_scripted_expert_keeps_its_successes_batched():
    sequential, batched = play_both_ways("scripted", "greedy", batch_size=2)
    assert_rows_equal(sequential, batched)
    assert all(r.row["success"] for r in batched), "the expert solves carrot 0-1 batched too"


@pytest.mark.sim
def test_a_dead_env_worker_names_its_episode():
    from envs import EnvWorkerError, make_batched_env

    envs = make_batched_env("carrot", 2)
    try:
        envs.reset([(3, 1), (4, 1)])
        envs._processes[1].kill()
        with pytest.raises(EnvWorkerError, match=r"carrot episode 4 seed 1 \(slot 1\) died during step"):
            envs.step(np.zeros((2, 7)))
    finally:
        envs.close()
