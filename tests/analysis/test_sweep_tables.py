"""The sweep's outputs (table.md / table.csv, deltas.md, table.png) from hand-made run folders: no simulator, no plan,
only ``(block, method, run_dir)`` entries."""

from __future__ import annotations

import math

import matplotlib.image
import pandas as pd
import pytest

from simpler_scale.analysis.paired import paired_table
from simpler_scale.analysis.runs import load_run
from simpler_scale.analysis.sweep_tables import SweepEntry, sweep_table, write_sweep_outputs
from simpler_scale.results.episodes import ROW_COLUMNS, ResultsStore

BLOCK = "spatialvla (tiny)"


def write_run(folder, method, outcomes, policy="spatialvla"):
    """outcomes: {(task, episode_id, seed): success}; rows appended as the driver appends them."""
    store = ResultsStore(folder)
    for (task, episode_id, seed), success in outcomes.items():
        store.append({**dict.fromkeys(ROW_COLUMNS), "policy": policy, "checkpoint": "tiny", "method": method,
                      "config_hash": method, "task": task, "episode_id": episode_id, "seed": seed,
                      "success": success, "first_success_step": 10 if success else None})
    return folder


def cells(line: str) -> list[str]:
    """The cells of a Markdown table row."""
    return [cell.strip() for cell in line.strip().strip("|").split("|")]


@pytest.fixture
def block(tmp_path):
    """greedy: carrot succeeds on seed 0 only (rates 100 / 0 → 50 ± 70.7); spoon never.
    scale: carrot always, spoon episode 0 on both seeds (50 / 50). Listed scale first, as a sweep file may."""
    keys = [(task, episode_id, seed) for seed in (0, 1) for episode_id in (0, 1) for task in ("carrot", "spoon")]
    greedy = write_run(tmp_path / "spatialvla_tiny_greedy", "greedy",
                       {k: k[0] == "carrot" and k[2] == 0 for k in keys})
    scale = write_run(tmp_path / "spatialvla_tiny_scale", "scale", {k: k[0] == "carrot" or k[1] == 0 for k in keys})
    return [(BLOCK, "scale", scale), (BLOCK, "greedy", greedy)]


def test_table_deltas_and_png_from_run_folders(block, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    markdown = write_sweep_outputs(block, out)
    assert markdown == (out / "table.md").read_text().strip()
    lines = markdown.splitlines()
    assert lines[2] == "| model | method | seeds | episodes | spoon | carrot | average |"
    assert lines[4] == "| spatialvla (tiny) | greedy | 2 | 8 | 0.0 ± 0.0 | 50.0 ± 70.7 | 25.0 ± 35.4 |"
    assert lines[5] == "|  | + scale | 2 | 8 | 50.0 ± 0.0 | 100.0 ± 0.0 | 75.0 ± 0.0 |"
    table = pd.read_csv(out / "table.csv")
    assert list(table["row"]) == ["greedy", "+ scale"]
    assert list(table["run"]) == ["spatialvla_tiny_greedy", "spatialvla_tiny_scale"]
    assert math.isclose(table.loc[0, "carrot_std"], 70.71, abs_tol=0.01)
    deltas = (out / "deltas.md").read_text()
    (_, _, scale), (_, _, greedy) = block
    expected, _, _ = paired_table(load_run(greedy), load_run(scale))
    assert list(expected["difference"]) == [50.0, 50.0, 50.0]  # spoon, carrot, all
    assert "## spatialvla (tiny): scale − greedy" in deltas
    for _, row in expected.iterrows():
        assert f"| {row.task} | {row.pairs} | {row.baseline_rate:.1f} | {row.run_rate:.1f} | +50.0 | " \
               f"[{row.ci_low:+.1f}, {row.ci_high:+.1f}] |" in deltas
    image = matplotlib.image.imread(out / "table.png")
    assert image.ndim == 3 and image.shape[0] > 100


def test_each_block_has_its_greedy_row_first_then_its_methods_in_order(block, tmp_path):
    pi0 = "pi0fast (tiny)"
    keys = [("carrot", e, 0) for e in range(4)]
    topk = write_run(tmp_path / "pi0fast_tiny_topk", "topk", dict.fromkeys(keys, True), "pi0fast")
    greedy = write_run(tmp_path / "pi0fast_tiny_greedy", "greedy", {k: k[1] < 2 for k in keys}, "pi0fast")
    topp = write_run(tmp_path / "pi0fast_tiny_topp", "topp", {k: k[1] < 1 for k in keys}, "pi0fast")
    entries = [block[0], (pi0, "topk", topk), (pi0, "greedy", greedy), block[1], SweepEntry(pi0, "topp", topp)]
    table = sweep_table(entries)
    assert list(zip(table["block"], table["row"], strict=True)) == [
        (BLOCK, "greedy"), (BLOCK, "+ scale"), (pi0, "greedy"), (pi0, "+ topk"), (pi0, "+ topp")]
    out = tmp_path / "out"
    out.mkdir()
    lines = write_sweep_outputs(entries, out).splitlines()
    assert [cells(line)[:2] for line in lines[4:]] == [
        ["spatialvla (tiny)", "greedy"], ["", "+ scale"], ["pi0fast (tiny)", "greedy"], ["", "+ topk"], ["", "+ topp"]]
    deltas = (out / "deltas.md").read_text()
    headings = [line for line in deltas.splitlines() if line.startswith("## ")]
    assert headings == ["## spatialvla (tiny): scale − greedy", "## pi0fast (tiny): topk − greedy",
                        "## pi0fast (tiny): topp − greedy"]
    assert "| carrot | 4 | 50.0 | 100.0 | +50.0 |" in deltas and "| carrot | 4 | 50.0 | 25.0 | -25.0 |" in deltas
    assert (out / "table.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_runs_without_episodes_and_blocks_without_greedy_are_left_out(block, tmp_path):
    lone = write_run(tmp_path / "pi0fast_tiny_scale", "scale", {("carrot", 0, 0): True}, "pi0fast")
    entries = [(BLOCK, "scale", block[0][2]), (BLOCK, "greedy", tmp_path / "not_played_yet"),
               ("pi0fast (tiny)", "scale", lone)]
    out = tmp_path / "out"
    out.mkdir()
    lines = write_sweep_outputs(entries, out).splitlines()
    assert [cells(line)[1] for line in lines[4:]] == ["+ scale", "+ scale"]  # no greedy row without episodes
    deltas = (out / "deltas.md").read_text()
    assert "(no block has both a greedy run and another method with finished episodes)" in deltas
    assert (out / "table.png").exists()


def test_a_sweep_without_finished_episodes_still_writes_every_file(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    assert write_sweep_outputs([(BLOCK, "greedy", tmp_path / "a"), (BLOCK, "scale", tmp_path / "b")], out) == \
        "(no finished episodes yet)"
    assert {p.name for p in out.iterdir()} == {"table.md", "table.csv", "deltas.md", "table.png"}
