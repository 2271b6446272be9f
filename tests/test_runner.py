"""The Worker API on the real simulator: EpisodeWorker plays batches, the driver appends rows, rows equal B = 1."""

from __future__ import annotations

import numpy as np
import pytest

from simpler_scale.config import resolve
from simpler_scale.results import ROW_COLUMNS
from simpler_scale.runner import EpisodeSpec, EpisodeWorker, RunIdentity, batches, policy_settings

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
