"""Results of real runs (the simulator, the scripted expert and the tiny model): one Parquet schema for all."""

from __future__ import annotations

import pandas as pd
import pyarrow.parquet as pq
import pytest

from simpler_scale.results import COLUMN_TYPES
from simpler_scale.run import main

pytestmark = [pytest.mark.sim, pytest.mark.slow]  # two short runs: about a minute on two cores


def test_runs_of_different_policies_read_together(tmp_path):
    """The scripted expert (no uncertainty, no model call) next to the tiny SpatialVLA (never succeeds): their
    Parquet files used to disagree on null-typed columns, so reading both failed."""
    expert, model = tmp_path / "expert", tmp_path / "model"
    common = ["--tasks", "carrot", "--episodes", "0:1", "--no-progress"]
    assert main(["--policy", "scripted", *common, "--out", str(expert)]) == 0
    assert main(["--policy", "spatialvla", "--checkpoint", "tiny", *common, "--out", str(model)]) == 0
    files = [expert / "episodes.parquet", model / "episodes.parquet"]
    schemas = [pq.read_schema(f) for f in files]
    assert schemas[0] == schemas[1]
    assert {name: schemas[0].field(name).type for name in COLUMN_TYPES} == COLUMN_TYPES
    both = pd.read_parquet(files)
    assert both["policy"].tolist() == ["scripted", "spatialvla"]
    assert both["u_mean"].isna().tolist() == [True, False]
    assert both["asset_source"].str.match(r"(stand-in|official) sha256:[0-9a-f]{16} /").all()
