"""The front door: ``python -m simpler_scale.run`` end to end on the real env, resume after kill -9, usage errors."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import yaml

from simpler_scale.run import main
from tests.conftest import quickstart_arguments
from tests.evaluation.commands import SHORT_EPISODE, rows, signal_after_first_episode, start, wait_for

pytestmark = pytest.mark.sim


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "simpler_scale.run", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout)


@pytest.mark.parametrize(("args", "expected"), [
    (["--policy", "nope"], "invalid choice: 'nope' (choose from 'openvla', 'pi0fast', 'remote', 'scripted', 'spatialvla')"),
    (["--policy", "pi0fast"], "has no official checkpoint to default to"),
])
def test_user_mistakes_exit_2_with_the_valid_choices(args, expected, tmp_path):
    """The command itself (a subprocess): argparse's own errors and a config error, never a traceback; the
    in-process table of bad inputs is tests/evaluation/test_bad_inputs.py."""
    result = run_cli(*args, "--out", str(tmp_path / "run"), timeout=120)
    assert result.returncode == 2, result.stderr
    assert expected in result.stderr
    assert "Traceback" not in result.stderr


def test_console_script_prints_its_own_name():
    script = Path(sys.executable).with_name("simpler-scale")
    if not script.exists():
        pytest.skip(f"the console script is not installed beside {sys.executable}")
    result = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("usage: simpler-scale ")


def test_offline_hub_id_error_says_how_to_continue(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    result = run_cli("--policy", "spatialvla", "--tasks", "carrot", "--episodes", "0:1",
                     "--out", str(tmp_path / "run"), timeout=300)
    assert result.returncode == 2, result.stderr
    assert "--checkpoint /path/to/folder" in result.stderr and "--checkpoint tiny" in result.stderr
    assert "Traceback" not in result.stderr


def test_end_to_end_results(demo_run):
    frame = pd.read_parquet(demo_run / "episodes.parquet")
    assert list(frame[["task", "episode_id", "seed"]].itertuples(index=False, name=None)) == [
        ("carrot", 8, 0), ("carrot", 10, 0)]
    assert (frame["policy"] == "spatialvla").all() and (frame["method"] == "scale").all()
    assert (frame["checkpoint"] == "imitation-carrot").all() and frame["success"].dtype == bool
    assert (frame["steps"] == 60).all()
    assert (frame["model_calls"] == 60).all()  # SpatialVLA: one model call per control step
    assert frame["u_mean"].notna().all() and (frame["u_max"] >= frame["u_mean"]).all()
    assert frame["gamma_mean"].between(0.5, 2.0).all() and (frame["gamma_mean"] != 1.0).all()
    assert (frame["policy_seconds"] > 0).all() and (frame["sim_seconds"] > 0).all()
    assert frame["asset_source"].notna().all()
    config = yaml.safe_load((demo_run / "config.yaml").read_text())
    assert config["scale"] == {"T0": 0.3, "alpha": 0.8, "kappa": 2.0, "sensitivity": 0.3}
    assert config["decoding"]["sampled_positions"] == 3 and len(config["config_hash"]) == 12
    assert "carrot" in (demo_run / "summary.md").read_text()
    assert (demo_run / "summary.csv").exists()


def test_end_to_end_recordings(demo_run):
    from tests.evaluation.rerun_files import read_entities

    files = sorted((demo_run / "recordings").rglob("*.rrd"))
    assert [f.relative_to(demo_run / "recordings").as_posix() for f in files] == [
        "carrot/episode008_seed0.rrd", "carrot/episode010_seed0.rrd"]
    entities = read_entities(files[0])
    for entity in ("camera/image", "camera/attention", "uncertainty/step", "uncertainty/ema", "uncertainty/delta",
                   "gamma", "tau/0", "tau/2", "uncertainty/token/translation_0", "uncertainty/token/rotation_1",
                   "uncertainty/token/gripper_2", "uncertainty/token/gripper_11", "action/x", "action/rz",
                   "action/gripper", "success", "instruction"):
        assert entity in entities, entity
    steps = lambda entity: sorted(row["step"] for row in entities[entity])  # noqa: E731
    for entity in ("camera/image", "camera/attention", "gamma", "uncertainty/step", "action/gripper", "success"):
        assert steps(entity) == list(range(60)), entity
    assert "tau/3" not in entities  # SCALE samples only the first 3 of SpatialVLA's 12 tokens
    assert "carrot" in str(entities["instruction"][0])


def test_rerun_resumes_without_duplicates(demo_run, capsys):
    before = (demo_run / "episodes.jsonl").read_text()
    assert main([*quickstart_arguments(), "--out", str(demo_run), "--no-progress"]) == 0
    assert (demo_run / "episodes.jsonl").read_text() == before


def test_other_configuration_in_the_same_folder_is_refused(demo_run, capsys):
    arguments = quickstart_arguments()
    arguments[arguments.index("--method") + 1] = "greedy"
    code = main([*arguments, "--out", str(demo_run), "--no-progress"])
    assert code == 2
    assert "method: 'scale' → 'greedy'" in capsys.readouterr().err


SCRIPTED_CARROT = ["--policy", "scripted", "--tasks", "carrot", "--set", f"env.max_steps={SHORT_EPISODE}", "--out"]
COMPARED = ["task", "episode_id", "seed", "success", "first_success_step", "any_grasped", "any_consecutive_grasp",
            "steps", "config_hash"]


def _popen(out: Path, *args: str) -> subprocess.Popen:
    return start("simpler_scale.run", *SCRIPTED_CARROT, str(out), *args, "--no-progress")


@pytest.fixture(scope="module")
def scripted_run(tmp_path_factory):
    """Two writers into one folder at once: the second is refused naming the first; every episode appears once."""
    out = tmp_path_factory.mktemp("scripted") / "run"
    first = _popen(out, "--episodes", "0:2")
    wait_for(f"the first writer's invocation in {out / 'run.log'}",
             lambda: (out / "run.log").exists() and "invocation" in (out / "run.log").read_text(), first)
    second = run_cli(*SCRIPTED_CARROT, str(out), "--episodes", "0:2", "--no-progress", timeout=300)
    _, stderr = first.communicate(timeout=600)
    assert first.returncode == 0, stderr
    return out, second


def test_a_second_concurrent_writer_is_refused(scripted_run):
    out, second = scripted_run
    assert second.returncode == 2, second.stderr
    assert "is being written by another run (pid " in second.stderr and " on host " in second.stderr
    assert "Traceback" not in second.stderr
    assert sorted(r["episode_id"] for r in rows(out / "episodes.jsonl")) == [0, 1]


def test_a_run_is_reproduced_from_its_own_config(scripted_run, tmp_path):
    out, _ = scripted_run
    for source in (["--config", str(out / "config.yaml")], ["--from", str(out)]):
        copy = tmp_path / source[0].strip("-")
        assert main([*source, "--out", str(copy), "--no-progress"]) == 0
        assert pd.read_parquet(copy / "episodes.parquet")[COMPARED].equals(
            pd.read_parquet(out / "episodes.parquet")[COMPARED])


def test_a_resume_with_nothing_left_prints_no_bar_and_keeps_the_covered_plan(scripted_run):
    out, _ = scripted_run
    result = run_cli(*SCRIPTED_CARROT, str(out), "--episodes", "0:1", timeout=300)
    assert result.returncode == 0, result.stderr
    assert "nothing left to run" in result.stderr and "ep/s" not in result.stderr
    assert yaml.safe_load((out / "config.yaml").read_text())["episodes"] == "0:2"  # what the folder covers
    assert (out / "run.log").read_text().count("invocation: ") == 2  # the refused writer logged nothing


@pytest.mark.slow
@pytest.mark.parametrize(("signum", "code", "cause"), [(signal.SIGTERM, 143, "SIGTERM"),
                                                        (signal.SIGINT, 130, "Ctrl-C")])
def test_a_signal_keeps_finished_episodes_and_writes_the_tables(signum, code, cause, tmp_path):
    out = tmp_path / "run"
    process = _popen(out, "--episodes", "0:2")
    stderr = signal_after_first_episode(process, out / "episodes.jsonl", signum)
    assert process.returncode == code, stderr
    assert "Traceback" not in stderr
    finished = rows(out / "episodes.jsonl")
    assert len(finished) == 1  # the signal came during the second episode (an episode takes seconds)
    assert len(pd.read_parquet(out / "episodes.parquet")) == len(finished)
    assert (out / "summary.md").exists()
    assert f"interrupted by {cause}" in (out / "run.log").read_text()
    assert main([*SCRIPTED_CARROT, str(out), "--episodes", "0:2", "--no-progress"]) == 0
    assert sorted(r["episode_id"] for r in rows(out / "episodes.jsonl")) == [0, 1]


def test_a_failed_command_never_blocks_the_corrected_one(tmp_path, capsys):
    """A checkpoint that cannot be loaded fails before the claim; a claim with no finished episode is taken anew."""
    from simpler_scale.evaluation.config import resolve
    from simpler_scale.evaluation.run_folder import claim

    out = tmp_path / "run"
    assert main(["--policy", "spatialvla", "--checkpoint", str(tmp_path / "missing"), "--tasks", "carrot",
                 "--out", str(out), "--no-progress"]) == 2
    assert not (out / "config.yaml").exists()
    stale = resolve("scripted", overrides=["scale.alpha=0.5"])
    claim(out, stale, "stale-hash", {"tasks": ["cube"], "episodes": "0:1", "seeds": [0]})
    assert main([*SCRIPTED_CARROT, str(out), "--episodes", "0", "--no-progress"]) == 0
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["scale"]["alpha"] == 0.8 and saved["tasks"] == ["carrot"] and saved["config_hash"] != "stale-hash"
    assert [r["episode_id"] for r in rows(out / "episodes.jsonl")] == [0]
