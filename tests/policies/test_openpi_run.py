"""End to end, offline: the openpi fixture's checkpoint plays a carrot episode through ``simpler_scale.run`` with
SCALE, and its converted folder gives identical rows."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from policies.pi0fast.conversion import convert_openpi

FIXTURE = Path(__file__).parents[1] / "fixtures" / "openpi-tiny" / "checkpoint"
NOT_OUTCOMES = ("sim_seconds", "policy_seconds", "record_seconds", "finished_at", "asset_source", "checkpoint",
                "config_hash")  # timings, and what names the checkpoint (so the configuration) differently

DECODING_STEPS = 24
"""The random tiny model never writes its terminator, so every call decodes to this bound (the preset's 256 would
make the two episodes minutes long); both loads get the same bound, which is all the comparison needs."""

pytestmark = [pytest.mark.sim, pytest.mark.slow]


def run(checkpoint: Path, out: Path) -> pd.DataFrame:
    done = subprocess.run([sys.executable, "-m", "simpler_scale.run", "--policy", "pi0fast", "--checkpoint",
                           str(checkpoint), "--method", "scale", "--tasks", "carrot", "--episodes", "0:1",
                           "--set", f"policy_options.max_decoding_steps={DECODING_STEPS}", "--no-progress", "--out",
                           str(out)], capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = pd.read_parquet(out / "episodes.parquet")
    return rows.drop(columns=[c for c in NOT_OUTCOMES if c in rows.columns])


def test_the_openpi_checkpoint_and_its_conversion_run_with_identical_rows(tmp_path):
    pytest.importorskip("tensorstore")
    direct = run(FIXTURE, tmp_path / "direct")
    converted = run(convert_openpi(str(FIXTURE), tmp_path / "converted"), tmp_path / "run-converted")
    assert len(direct) == 1
    pd.testing.assert_frame_equal(direct, converted)
