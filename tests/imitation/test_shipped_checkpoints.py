"""The shipped checkpoint (``checkpoints/imitation-carrot``): it loads by name, its recipe and training log are in
docs/imitation/, the Quickstart still plays exactly the rows measured when the README's figures were written, and it
still solves the carrot episode it solved greedily (regression guards on the port and the checkpoint)."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from policies.spatialvla.loading import SHIPPED_CHECKPOINTS, SHIPPED_FOLDER, load
from tests.conftest import REPO

QUICKSTART_MEASURED = [(8, True, -1.3827298774901364), (10, True, 2.158692206442356)]
"""(episode_id, success, u_mean) of the Quickstart (imitation-carrot + SCALE, carrot episodes 8 and 10, seed 0) as
measured on 2026-12-24 (B = 2; a row never depends on the batch size). Greedy solves 10 but not 8."""

SOLVED_CARROT_EPISODE = 10
"""A carrot episode ``imitation-carrot`` solved with greedy decoding in every measured run (items 10, 14 and 17 of
docs/imitation/record.md)."""


@pytest.mark.parametrize("name", SHIPPED_CHECKPOINTS)
def test_a_shipped_checkpoint_loads_by_name_and_its_recipe_and_log_are_documented(name):
    policy = load(name)
    assert policy.checkpoint == name and policy.processor.image_size == 112
    assert (SHIPPED_FOLDER / name / "model.safetensors").is_file()
    assert "python -m simpler_scale.train" in (REPO / "docs" / "imitation" / "recipes" / f"{name}.md").read_text()
    log = (REPO / "docs" / "imitation" / "logs" / f"{name}.train_log.jsonl").read_text().splitlines()
    assert json.loads(log[-1])["loss"] < 2.0  # trained: an untrained model's cross-entropy is about ln(8243) ≈ 9


@pytest.mark.sim
def test_the_quickstart_plays_as_measured_and_solves_its_episodes(demo_run):
    frame = pd.read_parquet(demo_run / "episodes.parquet")
    played = [(row.episode_id, row.success, row.u_mean) for row in frame.itertuples()]
    assert [(e, s) for e, s, _ in played] == [(e, s) for e, s, _ in QUICKSTART_MEASURED]
    assert [u for _, _, u in played] == pytest.approx([u for _, _, u in QUICKSTART_MEASURED], rel=1e-5)


@pytest.mark.sim
def test_imitation_carrot_solves_a_fixed_episode_greedily(tmp_path):
    from simpler_scale.run import main

    episodes = f"{SOLVED_CARROT_EPISODE}:{SOLVED_CARROT_EPISODE + 1}"
    code = main(["--policy", "spatialvla", "--checkpoint", "imitation-carrot", "--method", "greedy",
                 "--tasks", "carrot", "--episodes", episodes, "--out", str(tmp_path / "run"), "--no-progress"])
    assert code == 0
    row = pd.read_parquet(tmp_path / "run" / "episodes.parquet").iloc[0]
    assert (row.episode_id, row.success) == (SOLVED_CARROT_EPISODE, True)
