"""Sweeps: the sweep file's schema, the grid's run folders, the shared queue's order, resume, and the Table 3 outputs
(on run folders written with the real ResultsStore), then the shipped smoke sweep end to end on the simulator."""

from __future__ import annotations

import contextlib
import signal
from pathlib import Path

import pandas as pd
import pytest
import yaml

from simpler_scale import sweep
from simpler_scale.evaluation import grid
from simpler_scale.evaluation.cli import claim_folders, take_folders
from simpler_scale.evaluation.executors.queue import plan_work, replica_key, take_next
from simpler_scale.results.episodes import ROW_COLUMNS
from tests.evaluation.commands import (
    SHORT_EPISODE,
    assert_refuses_an_asset_dir_without_the_assets,
    rows,
    signal_after_first_episode,
    start,
)

REPO = Path(__file__).resolve().parents[2]

GOOD = {"name": "t", "tasks": ["carrot"], "episodes": "0:2", "seeds": [0],
        "runs": [{"policy": "spatialvla", "checkpoint": "tiny", "methods": ["greedy", "scale"]}]}


def write_sweep(tmp_path: Path, data) -> Path:
    path = tmp_path / "sweep.yaml"
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


@pytest.mark.parametrize(("data", "expected"), [
    ({**GOOD, "rusn": []}, "unknown key 'rusn'; valid keys: name, tasks, episodes, seeds, set, runs"),
    ({**GOOD, "runs": [{"policy": "spatialvla", "method": ["greedy"]}]}, "unknown key 'runs.0.method'"),
    ({k: v for k, v in GOOD.items() if k != "runs"}, "key 'runs' is required"),
    ({**GOOD, "runs": [{"policy": "octo", "methods": ["greedy"]}]},
     "key 'runs.0.policy': unknown policy 'octo'; choose from openvla, pi0fast, remote, scripted, spatialvla"),
    ({**GOOD, "seeds": ["a"]}, "key 'seeds.0'"),
    ({**GOOD, "runs": [{"policy": "spatialvla", "methods": []}]}, "key 'runs.0.methods'"),
    ({**GOOD, "runs": [{"policy": "spatialvla", "methods": ["scale", "scale"]}]}, "lists a method twice"),
    ({**GOOD, "runs": GOOD["runs"] * 2}, "runs.0 and runs.1 both make run folder 'spatialvla_tiny_greedy'"),
    ({**GOOD, "name": "a/b"}, "key 'name'"),
    ("- just\n- a list\n", "must hold a mapping"),
    ("name: [unclosed\n", "is not valid YAML"),
    ({**GOOD, "runs": [{"policy": "spatialvla", "checkpoint": "tiny", "methods": ["beam"]}]},
     "runs.0 (spatialvla, method beam): method = 'beam': unknown method 'beam'; choose from greedy"),
    ({**GOOD, "set": {"scale.T00": 1}}, "valid keys under scale: T0, alpha, kappa, sensitivity"),
    ({**GOOD, "tasks": ["sponge"]}, "valid tasks: spoon"),
    ({**GOOD, "episodes": "3:1"}, "episodes"),
    ({**GOOD, "runs": [{"policy": "scripted", "methods": ["scale"]}]}, "'scripted' emits no tokens"),
])
def test_bad_sweep_files_exit_2_naming_the_key(tmp_path, capsys, data, expected):
    code = sweep.main([str(write_sweep(tmp_path, data)), "--out", str(tmp_path / "out"), "--no-progress"])
    error = capsys.readouterr().err
    assert code == 2, error
    assert expected in error
    assert "Traceback" not in error
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir()), "nothing is written"


def test_missing_sweep_file_and_bad_flags_exit_2(tmp_path, capsys):
    assert sweep.main([str(tmp_path / "nope.yaml")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert sweep.main([str(write_sweep(tmp_path, GOOD)), "--workers", "0"]) == 2
    assert "--workers must be >= 1" in capsys.readouterr().err


def test_shipped_sweep_files_are_valid():
    table3 = grid.load_sweep(REPO / "configs" / "sweeps" / "table3.yaml")
    assert (table3.tasks, table3.episodes, table3.seeds) == ("all", "0:24", [0, 1, 2])
    assert [(r.policy, r.checkpoint) for r in table3.runs] == [
        ("spatialvla", "zero-shot"), ("spatialvla", "fine-tuned"), ("pi0fast", "HaomingSong/openpi0-fast-bridge-fft"),
        ("openvla", "zero-shot")]
    assert all(r.methods == ["greedy", "sampling", "topk", "topp", "scale"] for r in table3.runs)
    smoke = grid.load_sweep(REPO / "configs" / "sweeps" / "smoke.yaml")
    assert smoke.tasks == ["carrot"] and smoke.episodes == "0:2"
    assert all(r.checkpoint == "tiny" and r.methods == ["greedy", "scale"] for r in smoke.runs)
    carrot = grid.load_sweep(REPO / "configs" / "sweeps" / "imitation-carrot.yaml")
    assert (carrot.tasks, carrot.episodes, carrot.seeds) == (["carrot"], "0:24", [0, 1, 2])
    assert [(r.policy, r.checkpoint, r.methods) for r in carrot.runs] == [("spatialvla", "imitation-carrot", [
        "greedy", "sampling", "topk", "topp", "scale", "scale-decoding", "scale-visual"])]


def plan(tmp_path: Path, data: dict) -> list[grid.PlannedRun]:
    """The grid's runs with their folders claimed as a sweep claims them (the locks are released on return)."""
    planned = grid.plan_runs(grid.load_sweep(write_sweep(tmp_path, data)), tmp_path / "out")
    jobs = [p.job for p in planned]
    with contextlib.ExitStack() as locks:
        claim_folders(jobs, take_folders(jobs, locks))
    return planned


def test_each_run_gets_the_folder_and_config_of_the_equivalent_run_command(tmp_path):
    from simpler_scale import run
    from simpler_scale.evaluation.config import config_hash

    data = {**GOOD, "seeds": [0, 1], "set": {"scale.T0": 0.5, "methods.topk.k": 20}}
    planned = plan(tmp_path, data)
    assert [p.job.label for p in planned] == ["spatialvla_tiny_greedy", "spatialvla_tiny_scale"]
    scale = planned[1].job
    reference = run.config_from_args(run.parse_args(["--policy", "spatialvla", "--checkpoint", "tiny", "--method",
                                                     "scale", "--tasks", "carrot", "--episodes", "0:2", "--seeds",
                                                     "0,1", "--set", "scale.T0=0.5", "--set", "methods.topk.k=20"]))
    assert scale.config == reference
    assert scale.config_hash == config_hash(reference, "scale", "tiny")
    assert [s.key for s in scale.specs] == [("carrot", 0, 0), ("carrot", 1, 0), ("carrot", 0, 1), ("carrot", 1, 1)]
    saved = yaml.safe_load((scale.run_dir / "config.yaml").read_text())
    assert saved["config_hash"] == scale.config_hash and saved["scale"]["T0"] == 0.5


def test_a_changed_run_config_is_refused_for_a_folder_with_episodes(tmp_path, capsys):
    _, scale = plan(tmp_path, GOOD)
    scale.job.store.append(fake_row(scale.job, "carrot", 0, 0, False))
    changed = write_sweep(tmp_path, {**GOOD, "set": {"scale.T0": 0.5}})
    assert sweep.main([str(changed), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    error = capsys.readouterr().err
    assert "spatialvla_tiny_scale holds 1 episode(s) of a run with another configuration" in error
    assert "T0" in error and "Traceback" not in error
    assert len(scale.job.store.rows()) == 1, "nothing was played"


def fake_row(job, task: str, episode_id: int, seed: int, success: bool) -> dict:
    """A complete episode row as a worker returns it, for outputs tested without playing episodes."""
    row = dict.fromkeys(ROW_COLUMNS)
    row.update(policy=job.config["policy"], checkpoint="tiny", method=job.config["method"],
               config_hash=job.config_hash, task=task, episode_id=episode_id, seed=seed, success=success,
               any_grasped=success, any_consecutive_grasp=success, steps=60, model_calls=60, decode_failures=0,
               sim_seconds=1.0, policy_seconds=1.0, record_seconds=0.0, asset_source="test",
               finished_at="2026-01-01T00:00:00+00:00")
    return row


def test_one_queue_grouped_by_checkpoint_skips_finished_episodes(tmp_path):
    data = {**GOOD, "episodes": "0:3", "runs": [
        {"policy": "spatialvla", "checkpoint": "tiny", "methods": ["greedy"]},
        {"policy": "pi0fast", "checkpoint": "tiny", "methods": ["greedy"]},
        {"policy": "spatialvla", "checkpoint": "tiny", "methods": ["scale"]}]}
    planned = plan(tmp_path, data)
    jobs = [p.job for p in planned]
    assert [j.label for j in jobs] == ["spatialvla_tiny_greedy", "pi0fast_tiny_greedy", "spatialvla_tiny_scale"]
    jobs[0].store.append(fake_row(jobs[0], "carrot", 1, 0, True))
    items = plan_work(jobs, batch_size=2)
    order = [(jobs[i.job].label, [s.episode_id for s in i.specs]) for i in items]
    assert order == [("spatialvla_tiny_greedy", [0, 2]), ("spatialvla_tiny_scale", [0, 1]),
                     ("spatialvla_tiny_scale", [2]), ("pi0fast_tiny_greedy", [0, 1]), ("pi0fast_tiny_greedy", [2])]
    pi0fast = replica_key(jobs[items[3].job].config)
    queue = list(items)
    assert take_next(queue, jobs, pi0fast) is items[3], "a worker holding pi0-FAST keeps playing pi0-FAST"
    assert take_next(queue, jobs, None) is items[0]


def test_the_sweep_writes_each_run_folders_tables_then_its_own(tmp_path):
    """The table contents are tests/analysis/test_sweep_tables.py's; here the sweep's part: every run folder's own
    tables first, then the sweep's files from the planned runs."""
    data = {**GOOD, "tasks": ["carrot", "spoon"], "episodes": "0:2", "seeds": [0, 1],
            "runs": [{"policy": "spatialvla", "checkpoint": "tiny", "methods": ["scale", "greedy"]}]}
    scale, greedy = plan(tmp_path, data)
    for seed in (0, 1):
        for episode_id in (0, 1):
            greedy.job.store.append(fake_row(greedy.job, "carrot", episode_id, seed, seed == 0))
            scale.job.store.append(fake_row(scale.job, "carrot", episode_id, seed, True))
    out = tmp_path / "out"
    markdown = sweep.write_outputs([scale, greedy], out)
    assert markdown == (out / "table.md").read_text().strip()
    assert markdown.splitlines()[4] == "| spatialvla (tiny) | greedy | 2 | 4 | 50.0 ± 70.7 | 50.0 ± 70.7 |"
    assert all((out / name).exists() for name in ("table.csv", "deltas.md", "table.png"))
    for run in (greedy, scale):
        assert (run.job.run_dir / "summary.md").exists() and (run.job.run_dir / "episodes.parquet").exists()


@pytest.mark.sim
@pytest.mark.slow
def test_smoke_sweep_end_to_end_then_resumes_with_nothing_to_play(tmp_path, capfd):
    from simpler_scale.compare import main as compare_main

    smoke = yaml.safe_load((REPO / "configs" / "sweeps" / "smoke.yaml").read_text())
    smoke["runs"] = smoke["runs"][:1]  # SpatialVLA only: keeps the test short; the pi0-FAST entry is the same path
    smoke["set"] = {**smoke["set"], "env.max_steps": SHORT_EPISODE}
    path = write_sweep(tmp_path, smoke)
    out = tmp_path / "smoke"
    assert sweep.main([str(path), "--out", str(out), "--no-progress"]) == 0
    first = capfd.readouterr().err
    assert "sweep smoke: 2 runs, 4 episodes to play (0 of 4 already done)" in first
    assert "ETA" in first
    for method in ("greedy", "scale"):
        folder = out / f"spatialvla_tiny_{method}"
        assert {"config.yaml", "episodes.jsonl", "episodes.parquet", "summary.md", "summary.csv", "run.log"} <= {
            p.name for p in folder.iterdir()}
        frame = pd.read_parquet(folder / "episodes.parquet")
        assert sorted(frame["episode_id"]) == [0, 1] and (frame["method"] == method).all()
        assert len((folder / "run.log").read_text().splitlines()) == 2
    assert {"table.md", "table.csv", "deltas.md", "table.png"} <= {p.name for p in out.iterdir()}
    assert sweep.main([str(path), "--out", str(out), "--no-progress"]) == 0
    assert "0 episodes to play (4 of 4 already done)" in capfd.readouterr().err
    assert sum(1 for _ in (out / "spatialvla_tiny_scale" / "episodes.jsonl").open()) == 2
    assert compare_main([str(out / "spatialvla_tiny_greedy"), str(out / "spatialvla_tiny_scale")]) == 0


SCRIPTED_SWEEP = {"name": "scripted", "tasks": ["carrot"], "episodes": "0:3", "set": {"env.max_steps": SHORT_EPISODE},
                  "runs": [{"policy": "scripted", "methods": ["greedy"]}]}


def test_an_asset_dir_without_the_assets_exits_2_with_one_line(tmp_path):
    """As ``run`` (tests/envs/test_envs.py): an explicit MS_ASSET_DIR that lacks the assets is a user's mistake."""
    assert_refuses_an_asset_dir_without_the_assets("simpler_scale.sweep", str(write_sweep(tmp_path, SCRIPTED_SWEEP)),
                                                   "--out", str(tmp_path / "out"), "--no-progress",
                                                   empty=tmp_path / "empty")
    assert not (tmp_path / "out" / "scripted_default_greedy" / "config.yaml").exists(), "no folder is claimed"


@pytest.mark.sim
@pytest.mark.slow
def test_sigterm_ends_a_sweep_with_143_and_keeps_finished_episodes(tmp_path):
    out = tmp_path / "out"
    episodes = out / "scripted_default_greedy" / "episodes.jsonl"
    process = start("simpler_scale.sweep", str(write_sweep(tmp_path, SCRIPTED_SWEEP)), "--out", str(out),
                    "--no-progress")
    stderr = signal_after_first_episode(process, episodes, signal.SIGTERM)
    assert process.returncode == 143, stderr
    assert "terminated: finished episodes are saved" in stderr and "interrupted by SIGTERM" in stderr
    assert "Traceback" not in stderr
    assert 1 <= len(rows(episodes)) < 3
    assert sweep.main([str(write_sweep(tmp_path, SCRIPTED_SWEEP)), "--out", str(out), "--no-progress"]) == 0
    assert sorted(r["episode_id"] for r in rows(episodes)) == [0, 1, 2]
