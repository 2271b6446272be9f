"""What real runs leave in their folder (simulator, scripted expert, tiny model): one Parquet schema for every run,
and no complete-looking recording of an interrupted episode."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pandas as pd
import pyarrow.parquet as pq
import pytest

from simpler_scale.results.episodes import COLUMN_TYPES
from simpler_scale.run import main
from tests.evaluation.commands import SHORT_EPISODE, WAIT_SECONDS, wait_for

pytestmark = [pytest.mark.sim, pytest.mark.slow]  # two short runs: about a minute on two cores


def test_runs_of_different_policies_read_together(tmp_path):
    """The scripted expert (no uncertainty, no model call) next to the tiny SpatialVLA (never succeeds): their
    Parquet files used to disagree on null-typed columns, so reading both failed."""
    expert, model = tmp_path / "expert", tmp_path / "model"
    common = ["--tasks", "carrot", "--episodes", "0:1", "--set", f"env.max_steps={SHORT_EPISODE}", "--no-progress"]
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


def test_ctrl_c_during_a_recorded_run_keeps_every_finished_episode_whole_and_resume_redoes_the_cut_one(tmp_path):
    """The signal goes as soon as the first recording is being written, with no fixed sleep: SIMPLER's full 60 steps
    (seconds even on a fast machine) leave the episode running when it lands. A sleep after the file appeared once
    outlasted a shortened episode on a faster machine, and the signal fell between the two episodes."""
    out = tmp_path / "run"
    args = [sys.executable, "-m", "simpler_scale.run", "--policy", "scripted", "--tasks", "cube", "--episodes", "0:2",
            "--record", "--out", str(out), "--no-progress"]
    recordings = out / "recordings" / "cube"
    process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wait_for(f"a recording being written in {recordings}", lambda: list(recordings.glob("*.rrd.partial")), process)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=WAIT_SECONDS)
    assert process.returncode == 130, stderr
    finished = {json.loads(line)["episode_id"] for line in (out / "episodes.jsonl").read_text().splitlines()} \
        if (out / "episodes.jsonl").exists() else set()
    complete = {int(p.name[len("episode"):][:3]) for p in recordings.glob("*.rrd")}
    partial = {int(p.name[len("episode"):][:3]) for p in recordings.glob("*.rrd.partial")}
    # every finished row has its whole recording; the one episode cut short left its partial file, or, stopped after
    # its recording was closed but before its row was written, a whole file without a row (the resume redoes it)
    unfinished = partial | (complete - finished)
    assert finished <= complete and len(unfinished) == 1 and not partial & complete
    result = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in recordings.iterdir()) == ["episode000_seed0.rrd", "episode001_seed0.rrd"]
