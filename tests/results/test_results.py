"""The episode table: crash-safe appends, resume keys, and the paper-layout summary against hand-computed numbers."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from simpler_scale.results.episodes import ROW_COLUMNS, DuplicateEpisodeError, ResultsStore, rows_to_frame
from simpler_scale.results.folder import EPISODES_FILE
from simpler_scale.results.summary import summarize, summary_markdown, write_tables


def row(task="carrot", episode_id=0, seed=0, success=False, first_success_step=None, method="greedy", **extra):
    base = dict.fromkeys(ROW_COLUMNS)
    base.update(policy="spatialvla", checkpoint="tiny", method=method, config_hash="abc123", task=task,
                episode_id=episode_id, seed=seed, success=success, first_success_step=first_success_step,
                steps=60, finished_at="2026-01-01T00:00:00+00:00")
    base.update(extra)
    return base


def test_append_round_trips_plain_values(tmp_path):
    store = ResultsStore(tmp_path / "run")
    store.append(row(success=np.bool_(True), first_success_step=np.int64(41), u_mean=np.float32(0.25),
                     u_max=float("nan"), gamma_mean=1.5, extra_note="kept"))
    (stored,) = store.rows()
    assert stored["success"] is True and stored["first_success_step"] == 41 and stored["u_mean"] == 0.25
    assert stored["u_max"] is None  # NaN is not JSON: stored as null
    assert stored["extra_note"] == "kept"
    line = (tmp_path / "run" / EPISODES_FILE).read_bytes()
    assert line.endswith(b"\n") and line.count(b"\n") == 1 and json.loads(line)["task"] == "carrot"


def test_finished_at_defaults_to_now(tmp_path):
    store = ResultsStore(tmp_path)
    without = row()
    del without["finished_at"]
    store.append(without)
    assert store.rows()[0]["finished_at"].startswith(str(pd.Timestamp.now(tz="UTC").year))


def test_rows_missing_columns_or_with_a_non_bool_success_are_rejected(tmp_path):
    store = ResultsStore(tmp_path)
    incomplete = row()
    del incomplete["u_mean"], incomplete["decode_failures"]
    with pytest.raises(ValueError, match="u_mean, decode_failures"):
        store.append(incomplete)
    with pytest.raises(ValueError, match="bool"):
        store.append(row(success=1))
    assert store.rows() == []


def test_done_keys_are_task_episode_seed(tmp_path):
    store = ResultsStore(tmp_path)
    for key in [("carrot", 0, 0), ("carrot", 1, 0), ("spoon", 0, 2)]:
        store.append(row(*key))
    assert store.done_keys() == {("carrot", 0, 0), ("carrot", 1, 0), ("spoon", 0, 2)}
    assert ResultsStore(tmp_path / "missing").done_keys() == set()


@pytest.mark.parametrize("torn", ["prefix", "unterminated whole row"])
def test_a_torn_tail_is_ignored_and_cut_by_the_next_append(tmp_path, torn):
    store = ResultsStore(tmp_path)
    store.append(row(episode_id=0))
    unfinished = json.dumps(row(episode_id=1)).encode()
    with open(store.path, "ab") as handle:  # what a crash in the middle of an append leaves: no newline
        handle.write(unfinished[:57] if torn == "prefix" else unfinished)
    assert [r["episode_id"] for r in store.rows()] == [0] and store.torn_lines == 1
    assert store.done_keys() == {("carrot", 0, 0)}  # so a resumed run redoes episode 1
    store.append(row(episode_id=1))
    assert [r["episode_id"] for r in store.rows()] == [0, 1] and store.torn_lines == 0
    assert store.path.read_bytes().count(b"\n") == 2


def test_an_unreadable_middle_line_is_skipped_and_counted(tmp_path):
    store = ResultsStore(tmp_path)
    store.append(row(episode_id=0))
    with open(store.path, "ab") as handle:
        handle.write(b"\x00\x00garbage\n")
    store.append(row(episode_id=2))
    assert [r["episode_id"] for r in store.rows()] == [0, 2] and store.torn_lines == 1


WRITER = textwrap.dedent("""
    import sys
    from simpler_scale.results.episodes import ROW_COLUMNS, ResultsStore
    store = ResultsStore(sys.argv[1])
    for episode in range(100000):
        row = dict.fromkeys(ROW_COLUMNS)
        row.update(policy="p", checkpoint="c", method="m", task="cube", episode_id=episode, seed=0, success=False,
                   padding="x" * 20000)
        store.append(row)
        print(episode, flush=True)
""")


def test_kill_9_mid_run_leaves_every_finished_row_readable(tmp_path):
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    confirmed = []
    while len(confirmed) < 40:
        line = writer.stdout.readline()
        assert line, "the writer stopped before it was killed"
        confirmed.append(int(line))
    writer.send_signal(signal.SIGKILL)  # lands wherever the writer is: between rows or inside append()
    writer.wait(timeout=30)
    assert writer.returncode == -signal.SIGKILL
    stored = [r["episode_id"] for r in ResultsStore(tmp_path).rows()]
    assert stored == list(range(len(stored)))  # in order, none duplicated, none half-written
    assert set(confirmed) <= set(stored)  # every append that returned is there
    assert ResultsStore(tmp_path).torn_lines <= 1


def test_frame_puts_the_row_columns_first_with_typed_keys(tmp_path):
    store = ResultsStore(tmp_path)
    store.append(row(episode_id=3, seed=1, success=True, first_success_step=30, note="x"))
    frame = store.frame()
    assert list(frame.columns) == [*ROW_COLUMNS, "note"]
    assert frame["success"].dtype == bool and frame["episode_id"].dtype.kind == "i" and frame["seed"].dtype.kind == "i"
    assert list(ResultsStore(tmp_path / "none").frame().columns) == list(ROW_COLUMNS)


def hand_made_frame() -> pd.DataFrame:
    """greedy: 2 seeds × (spoon, carrot, eggplant) × 4 episodes; scale: 1 seed × (carrot, cube) × 2 episodes.

    greedy final-step successes per seed: spoon 2/4, 3/4; carrot 1/4, 1/4; eggplant 4/4, 2/4. Seed 0 carrot also
    has an episode that succeeded at step 12 but not at the end (any-step success only)."""
    rows = []
    successes = {(0, "spoon"): 2, (1, "spoon"): 3, (0, "carrot"): 1, (1, "carrot"): 1, (0, "eggplant"): 4,
                 (1, "eggplant"): 2}
    for (seed, task), count in successes.items():
        for episode in range(4):
            success = episode < count
            first = 40 if success else (12 if (seed, task, episode) == (0, "carrot", 3) else None)
            rows.append(row(task, episode, seed, success, first))
    rows += [row("cube", 0, 0, True, 20, method="scale"), row("cube", 1, 0, False, None, method="scale"),
             row("carrot", 0, 0, True, 50, method="scale"), row("carrot", 1, 0, True, 33, method="scale")]
    return rows_to_frame(rows[::-1])  # input order must not matter


def test_summary_numbers_match_hand_computation():
    summary = summarize(hand_made_frame()).set_index("method")
    greedy, scale = summary.loc["greedy"], summary.loc["scale"]
    assert greedy["seeds"] == 2 and greedy["episodes"] == 24 and scale["seeds"] == 1 and scale["episodes"] == 4
    # per seed: spoon 50 / 75, carrot 25 / 25, eggplant 100 / 50, average 58.33 / 50
    expected = {"spoon": 62.5, "carrot": 25.0, "eggplant": 75.0, "average": (175 / 3 + 50) / 2}
    expected_std = {"spoon": 25 / math.sqrt(2), "carrot": 0.0, "eggplant": 50 / math.sqrt(2),
                    "average": (175 / 3 - 50) / math.sqrt(2)}  # sample std of two values: |a − b| / √2
    for name, value in expected.items():
        assert greedy[name] == pytest.approx(value)
        assert greedy[f"{name}_std"] == pytest.approx(expected_std[name])
    assert math.isnan(greedy["cube"])  # greedy never ran cube
    # any step: seed 0 carrot 2/4 → carrot 50 / 25
    assert greedy["any_step_carrot"] == pytest.approx(37.5)
    assert greedy["any_step_carrot_std"] == pytest.approx(25 / math.sqrt(2))
    assert greedy["any_step_spoon"] == pytest.approx(62.5)
    assert greedy["any_step_average"] == pytest.approx(((50 + 50 + 100) / 3 + 50) / 2)
    # scale: one seed, carrot 2/2, cube 1/2; the std is undefined
    assert (scale["carrot"], scale["cube"], scale["average"]) == (100.0, 50.0, 75.0)
    assert math.isnan(scale["carrot_std"]) and math.isnan(scale["average_std"])
    assert math.isnan(scale["spoon"])


def test_summary_columns_follow_the_paper_order():
    summary = summarize(hand_made_frame())
    rates = [c for c in summary.columns if c not in ("policy", "checkpoint", "method", "seeds", "episodes")
             and not c.endswith("_std") and not c.startswith("any_step_")]
    assert rates == ["spoon", "carrot", "cube", "eggplant", "average"]
    assert list(summary["method"]) == ["scale", "greedy"]  # first appearance in the (reversed) table


def test_an_unknown_task_comes_after_the_paper_tasks():
    frame = rows_to_frame([row("zucchini", 0), row("cube", 0), row("apple", 0)])
    assert [c for c in summarize(frame).columns if c in ("zucchini", "cube", "apple")] == ["cube", "apple", "zucchini"]


def test_a_seed_missing_a_task_has_no_average():
    frame = rows_to_frame([row("carrot", 0, 0, True), row("spoon", 0, 0, False), row("carrot", 0, 1, False)])
    summary = summarize(frame).iloc[0]
    assert summary["carrot"] == 50.0 and summary["spoon"] == 0.0
    assert summary["average"] == 50.0 and math.isnan(summary["average_std"])  # only seed 0 ran both tasks


def test_summary_markdown_is_the_paper_layout():
    markdown = summary_markdown(summarize(hand_made_frame()))
    lines = markdown.splitlines()
    assert lines[0].startswith("### Success rate (%), final step")
    assert "| policy | checkpoint | method | seeds | episodes | spoon | carrot | cube | eggplant | average |" in lines
    assert "| spatialvla | tiny | greedy | 2 | 24 | 62.5 ± 17.7 | 25.0 ± 0.0 |  | 75.0 ± 35.4 | 54.2 ± 5.9 |" in lines
    assert "| spatialvla | tiny | scale | 1 | 4 |  | 100.0 | 50.0 |  | 75.0 |" in lines
    any_step = lines[lines.index(next(line for line in lines if "ANY step" in line)):]
    assert "| spatialvla | tiny | greedy | 2 | 24 | 62.5 ± 17.7 | 37.5 ± 17.7 |  | 75.0 ± 35.4 | 58.3 ± 11.8 |" \
        in any_step


def test_write_tables_writes_parquet_csv_and_markdown_atomically(tmp_path):
    store = ResultsStore(tmp_path)
    for values in hand_made_frame().to_dict("records"):
        store.append({k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in values.items()})
    summary = write_tables(store)
    parquet = pd.read_parquet(tmp_path / "episodes.parquet")
    assert len(parquet) == 28 and parquet["success"].sum() == 16
    assert parquet[["task", "episode_id", "seed"]].equals(store.frame()[["task", "episode_id", "seed"]])
    csv = pd.read_csv(tmp_path / "summary.csv")
    assert csv["spoon"].tolist()[1] == pytest.approx(62.5) and csv["spoon_std"].tolist()[1] == pytest.approx(17.678, 1e-3)
    assert (tmp_path / "summary.md").read_text() == summary_markdown(summary) + "\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episodes.jsonl", "episodes.parquet", "summary.csv",
                                                          "summary.md"]  # no temp files left behind


def test_the_store_refuses_a_second_row_for_an_episode_it_holds(tmp_path):
    store = ResultsStore(tmp_path)
    store.append(row(task="carrot", episode_id=1, seed=0))
    store.append(row(task="carrot", episode_id=1, seed=1))  # another seed is another episode
    with pytest.raises(DuplicateEpisodeError, match=r"already holds task 'carrot' episode 1 seed 0"):
        store.append(row(task="carrot", episode_id=1, seed=0, success=True))
    with pytest.raises(DuplicateEpisodeError):  # a fresh store of the same folder knows the keys from the file
        ResultsStore(tmp_path).append(row(task="carrot", episode_id=1, seed=1))
    assert [(r["episode_id"], r["seed"], r["success"]) for r in store.rows()] == [(1, 0, False), (1, 1, False)]


def test_parquet_schema_is_declared_not_inferred(tmp_path):
    """A run without any success or uncertainty (the scripted expert's nulls) and one with them: same schema, so
    pandas reads both files together (it failed with "Unsupported cast from int64 to null")."""
    expert, model = ResultsStore(tmp_path / "expert"), ResultsStore(tmp_path / "model")
    expert.append(row(policy="scripted", episode_id=0))
    model.append(row(episode_id=0, success=True, first_success_step=41, u_mean=0.2, u_max=0.5, gamma_mean=1.1,
                     model_calls=60, decode_failures=0))
    for store in (expert, model):
        write_tables(store)
    files = [expert.run_dir / "episodes.parquet", model.run_dir / "episodes.parquet"]
    schemas = [pq.read_schema(f) for f in files]
    assert schemas[0] == schemas[1]
    assert schemas[0].field("first_success_step").type == pa.int64() and schemas[0].field("u_mean").type == pa.float64()
    both = pd.read_parquet(files)
    assert both["policy"].tolist() == ["scripted", "spatialvla"]
    assert both["first_success_step"].isna().tolist() == [True, False] and both["first_success_step"].iloc[1] == 41
