"""End to end, offline: the tiny OpenVLA plays two carrot episodes with SCALE through ``simpler_scale.run``, recorded,
with γ moving; ``--batch-size 2`` gives the same rows."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from simpler_scale.run import main

pytestmark = [pytest.mark.sim, pytest.mark.slow]
NOT_OUTCOMES = ("sim_seconds", "policy_seconds", "record_seconds", "finished_at")
FLOAT_SUMMARIES = ("u_mean", "u_max", "gamma_mean", "p_max_mean")  # float32 GEMMs round differently per batch size


def run(out, *extra: str) -> pd.DataFrame:
    assert main(["--policy", "openvla", "--checkpoint", "tiny", "--method", "scale", "--tasks", "carrot",
                 "--episodes", "0:2", "--set", "env.max_steps=4", "--no-progress", "--out", str(out), *extra]) == 0
    return pd.read_parquet(out / "episodes.parquet").sort_values("episode_id").reset_index(drop=True)


def test_openvla_tiny_runs_scale_recorded_and_batched_rows_equal(tmp_path):
    alone = run(tmp_path / "alone", "--record")
    steps = pd.read_parquet(tmp_path / "alone" / "steps.parquet")
    assert len(alone) == 2 and sorted(p.name for p in (tmp_path / "alone" / "recordings" / "carrot").glob("*.rrd")) \
        == ["episode000_seed0.rrd", "episode001_seed0.rrd"]
    for _, episode in steps.groupby("episode_id"):
        gammas = episode.sort_values("step")["gamma"].to_numpy()
        assert gammas[0] == gammas[1] == 1.0 and np.all(gammas[2:] != 1.0)
    together = run(tmp_path / "together", "--batch-size", "2")
    exact = [c for c in alone.columns if c not in NOT_OUTCOMES + FLOAT_SUMMARIES]
    pd.testing.assert_frame_equal(alone[exact], together[exact])
    np.testing.assert_allclose(alone[list(FLOAT_SUMMARIES)].to_numpy(float),
                               together[list(FLOAT_SUMMARIES)].to_numpy(float), rtol=1e-5)
