"""The shipped reference checkpoints: they load by name with their recipe, and ``reference`` still plays the README's
job exactly as it did when its results were measured, and ``imitation-carrot`` still solves the episode it solved
(regression guards on the port and the checkpoints)."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from policies.spatialvla.loading import REFERENCE_CHECKPOINTS, REFERENCE_FOLDER, load

MEASURED = [(0, False, 3.5144652966823835), (1, False, 3.6097405448348994)]
"""(episode_id, success, u_mean) of ``reference`` + SCALE on carrot episodes 0 and 1 in the README's measured run
(B = 2; a row never depends on the batch size)."""

SOLVED_CARROT_EPISODE = 10
"""A carrot episode ``imitation-carrot`` solved with greedy decoding in every measured run (items 7, 9 and 10 of
docs/imitation/record.md)."""


@pytest.mark.parametrize("name", REFERENCE_CHECKPOINTS)
def test_a_reference_checkpoint_loads_by_name_with_its_recipe(name):
    policy = load(name)
    assert policy.checkpoint == name and policy.processor.image_size == 112
    folder = REFERENCE_FOLDER / name
    assert "python -m simpler_scale.train" in (folder / "RECIPE.md").read_text()
    log = [json.loads(line) for line in (folder / "train_log.jsonl").read_text().splitlines()]
    assert log[-1]["loss"] < 2.0  # trained: an untrained model's cross-entropy is about ln(8243) ≈ 9


@pytest.mark.sim
def test_reference_plays_the_readme_job_as_measured(demo_run):
    frame = pd.read_parquet(demo_run / "episodes.parquet")
    played = [(row.episode_id, row.success, row.u_mean) for row in frame.itertuples()]
    assert [(e, s) for e, s, _ in played] == [(e, s) for e, s, _ in MEASURED]
    assert [u for _, _, u in played] == pytest.approx([u for _, _, u in MEASURED], rel=1e-5)


@pytest.mark.sim
def test_reference_carrot_solves_a_fixed_episode_greedily(tmp_path):
    from simpler_scale.run import main

    episodes = f"{SOLVED_CARROT_EPISODE}:{SOLVED_CARROT_EPISODE + 1}"
    code = main(["--policy", "spatialvla", "--checkpoint", "imitation-carrot", "--method", "greedy",
                 "--tasks", "carrot", "--episodes", episodes, "--out", str(tmp_path / "run"), "--no-progress"])
    assert code == 0
    row = pd.read_parquet(tmp_path / "run" / "episodes.parquet").iloc[0]
    assert (row.episode_id, row.success) == (SOLVED_CARROT_EPISODE, True)
