"""The uncertainty analysis on hand-made run folders with known answers, its usage errors, and a real tiny run."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from sklearn.metrics import roc_auc_score

from simpler_scale.analysis.calibration import FIGURES, analyze, over_time, pmax_bins
from simpler_scale.analysis.runs import load_run
from simpler_scale.analysis.stats import auroc, bootstrap_interval
from simpler_scale.analyze import main
from simpler_scale.core.traces import StepRecord, StepTrace, TokenTrace
from simpler_scale.results.episodes import ROW_COLUMNS, ResultsStore
from simpler_scale.results.steps import StepsStore
from simpler_scale.results.summary import write_tables

STEPS = 4


def make_run(run_dir: Path, episodes: list[dict], method: str = "scale") -> Path:
    """A run folder as the driver writes it: per episode its steps part, then its row; then the Parquet tables.

    Each episode dict gives ``success`` and ``p_max`` (every active token's top probability), optionally ``u``
    (the step uncertainty at every call), ``task`` and ``call_every`` (a model call every k-th step, default 1;
    0: never, as the scripted expert)."""
    results, steps = ResultsStore(run_dir), StepsStore(run_dir, done=[])
    for episode_id, episode in enumerate(episodes):
        u, call_every = episode.get("u", 1.0 - episode["p_max"]), episode.get("call_every", 1)
        keys = {"policy": "spatialvla", "checkpoint": "tiny", "method": method,
                "task": episode.get("task", "carrot"), "episode_id": episode_id, "seed": 0}
        trace = StepTrace(gamma=1.5, tokens=[TokenTrace(position=0, factor="translation", token_id=1, u=u, tau=0.3,
                                                        active=True, p_max=episode["p_max"])], u=u, ema=u, delta=0.0)
        records = [StepRecord(t, trace if call_every and t % call_every == 0 else None, np.zeros(7), {
            "success": episode["success"] and t == STEPS - 1, "src_on_target": False, "is_src_obj_grasped": False,
            "consecutive_grasp": False, "grasping": False, "elapsed_steps": t + 1}) for t in range(STEPS)]
        steps.write(keys, records)
        called = {"u_mean": u, "u_max": u, "gamma_mean": 1.5, "p_max_mean": episode["p_max"]} if call_every else {}
        results.append({**dict.fromkeys(ROW_COLUMNS), **keys, "success": episode["success"], **called})
    write_tables(results)
    return run_dir


def test_a_perfect_separator_has_auroc_1_its_reverse_0_and_a_constant_one_half():
    failed = np.array([True, True, False, False, False])
    assert auroc(np.array([0.9, 0.8, 0.1, 0.2, 0.3]), failed) == 1.0
    assert auroc(np.array([0.1, 0.2, 0.9, 0.8, 0.7]), failed) == 0.0
    assert auroc(np.full(5, 0.4), failed) == 0.5
    assert math.isnan(auroc(np.array([0.1, 0.2]), np.array([True, True])))  # one class: undefined, not a crash
    assert bootstrap_interval(np.array([0.9, 0.8, 0.1, 0.2, 0.3]), failed) == (1.0, 1.0)
    assert bootstrap_interval(np.full(5, 0.4), failed) == (0.5, 0.5)
    assert all(math.isnan(v) for v in bootstrap_interval(np.array([0.1, 0.2]), np.array([False, False])))


def test_the_bootstrap_interval_contains_the_estimate_and_is_seeded():
    rng = np.random.default_rng(1)
    failed = rng.random(80) < 0.4
    scores = 1.5 * failed + rng.normal(0, 1.0, 80).round(1)  # informative, with ties
    estimate = auroc(scores, failed)
    assert estimate == pytest.approx(roc_auc_score(failed, scores))
    low, high = bootstrap_interval(scores, failed, resamples=500, seed=3)
    assert 0.5 < low < estimate < high < 1.0
    assert bootstrap_interval(scores, failed, resamples=500, seed=3) == (low, high)
    assert bootstrap_interval(scores, failed, resamples=500, seed=4) != (low, high)


def test_success_by_p_max_uses_deciles_with_known_counts(tmp_path):
    p_max = np.linspace(0.01, 1.0, 100)
    run = load_run(make_run(tmp_path / "run", [{"success": bool(p > 0.5), "p_max": float(p)} for p in p_max]),
                   steps=True)
    bins = pmax_bins(run)
    assert bins["bin"].tolist() == list(range(1, 11)) and (bins["episodes"] == 10).all()
    assert bins["successes"].tolist() == [0] * 5 + [10] * 5
    assert bins["p_max_low"].iloc[0] == pytest.approx(0.01) and bins["p_max_high"].iloc[-1] == pytest.approx(1.0)
    assert bins["ci_high"].iloc[0] == pytest.approx(0.2775, abs=1e-4)  # Wilson 95 % for 0 of 10
    assert bins["ci_low"].iloc[-1] == pytest.approx(0.7225, abs=1e-4)  # and for 10 of 10
    few = pmax_bins(run, min_per_bin=30)  # 100 // 30: three quantile bins
    assert few["episodes"].tolist() == [34, 33, 33]
    tied = load_run(make_run(tmp_path / "tied", [{"success": True, "p_max": 0.5}] * 30), steps=True)
    assert pmax_bins(tied)["episodes"].tolist() == [30]  # coinciding quantile edges collapse into one bin


def test_over_time_averages_u_and_gamma_per_step_by_outcome(tmp_path):
    run = load_run(make_run(tmp_path / "run", [{"success": True, "p_max": 0.5, "u": 1.0},
                                               {"success": True, "p_max": 0.5, "u": 3.0},
                                               {"success": False, "p_max": 0.5, "u": 7.0}]), steps=True)
    series = over_time(run)
    success_u = series[(series["series"] == "u") & (series["outcome"] == "success")]
    assert success_u["step"].tolist() == list(range(STEPS)) and (success_u["mean"] == 2.0).all()
    assert (success_u["episodes"] == 2).all()
    assert success_u["band_high"].iloc[0] == pytest.approx(2.0 + 1.959963984540054 * 1.0)  # SEM of {1, 3} is 1
    failure_u = series[(series["series"] == "u") & (series["outcome"] == "failure")]
    assert (failure_u["mean"] == 7.0).all() and (failure_u["band_low"] == 7.0).all()  # one episode: no band
    assert (series.loc[series["series"] == "gamma", "mean"] == 1.5).all()


def test_steps_without_a_model_call_are_left_out_of_their_steps_mean(tmp_path):
    run = load_run(make_run(tmp_path / "run", [{"success": True, "p_max": 0.5, "u": 2.0, "call_every": 2},
                                               {"success": True, "p_max": 0.5, "u": 4.0, "call_every": 1}]),
                   steps=True)
    series = over_time(run)
    u = series[series["series"] == "u"].set_index("step")
    assert u["mean"].tolist() == [3.0, 4.0, 3.0, 4.0] and u["episodes"].tolist() == [2, 1, 2, 1]


def test_a_run_without_uncertainties_is_analysed_with_undefined_aurocs(tmp_path):
    scripted = make_run(tmp_path / "scripted", [{"success": i < 2, "p_max": 0.5, "call_every": 0} for i in range(4)])
    analysis = analyze([scripted], resamples=50)
    assert (analysis.aurocs["note"] == "undefined: no predictor values").all()
    assert analysis.bins.empty and analysis.over_time.empty
    assert "(no episode has p_max values)" in analysis.report
    assert analysis.comparison["success_rate"].tolist() == [0.5]


def test_analyze_writes_the_report_tables_and_figures_and_compares_methods(tmp_path, capsys):
    separating = [{"success": i % 2 == 0, "p_max": 0.9 if i % 2 == 0 else 0.2, "task": ("carrot", "spoon")[i // 10]}
                  for i in range(20)]
    useless = [{"success": i % 2 == 0, "p_max": 0.5, "task": ("carrot", "spoon")[i // 10]} for i in range(20)]
    first, second = make_run(tmp_path / "scale", separating), make_run(tmp_path / "greedy", useless, "greedy")
    out = tmp_path / "report"
    assert main([str(first), str(second), "--out", str(out), "--bootstrap", "200"]) == 0
    printed = capsys.readouterr().out
    assert "scale: 20 episodes, success 50.0 %" in printed and f"to {out}" in printed
    assert "AUROC for failure, 1-p_max_mean: 1.000 [1.000, 1.000]" in printed
    assert "AUROC for failure, u_mean: 0.500 [0.500, 0.500]" in printed  # greedy: every episode looks the same
    for name in ("analysis.md", "analysis.csv", *FIGURES):
        assert (out / name).stat().st_size > 0, name
    tables = pd.read_csv(out / "analysis.csv")
    assert set(tables["section"]) == {"comparison", "auroc", "pmax_bins", "over_time"}
    comparison = tables[tables["section"] == "comparison"].set_index("run")
    assert comparison.loc["scale", "auroc_u_max"] == 1.0 and comparison.loc["greedy", "method"] == "greedy"
    per_task = tables[(tables["section"] == "auroc") & (tables["run"] == "scale")]
    assert set(per_task["task"]) == {"carrot", "spoon", "all"} and (per_task["auroc"] == 1.0).all()
    assert "| scale | spoon | 10 | 5 |" in (out / "analysis.md").read_text()


def test_one_class_is_reported_as_undefined(tmp_path):
    analysis = analyze([make_run(tmp_path / "run", [{"success": False, "p_max": 0.3}] * 3)], resamples=50)
    assert (analysis.aurocs["note"] == "undefined: only failures").all() and analysis.aurocs["auroc"].isna().all()
    assert "undefined: only failures" in analysis.report
    assert analysis.out == tmp_path / "run" / "analysis"


def test_usage_errors_exit_2_with_one_message(tmp_path, capsys):
    run = make_run(tmp_path / "run", [{"success": True, "p_max": 0.5}])
    (tmp_path / "plain").mkdir()
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "episodes.parquet").write_bytes((run / "episodes.parquet").read_bytes())
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    cases = [([str(tmp_path / "missing")], "is not a folder"),
             ([str(tmp_path / "plain")], "holds no episodes.parquet"),
             ([str(tmp_path / "old")], "holds no steps.parquet"),
             ([str(run), "--out", str(blocker / "sub")], "cannot write the analysis to")]
    for args, message in cases:
        assert main(args) == 2
        error = capsys.readouterr().err
        assert message in error and error.count("\n") == 1 and "Traceback" not in error


@pytest.mark.sim
@pytest.mark.slow
def test_the_readme_run_writes_its_steps_and_analyzes(demo_run, tmp_path):
    """The README's job end to end (the session's ``demo_run``: the Quickstart, imitation-carrot + SCALE on two carrot
    episodes), then the analysis."""
    run, out = demo_run, tmp_path / "analysis"
    steps, episodes = pd.read_parquet(run / "steps.parquet"), pd.read_parquet(run / "episodes.parquet")
    assert len(steps) == 120 and not steps.duplicated(["task", "episode_id", "seed", "step"]).any()
    assert steps["model_call"].all()  # SpatialVLA: one model call per control step
    for row in episodes.itertuples():
        mine = steps[steps["episode_id"] == row.episode_id]
        assert mine["step"].tolist() == list(range(60)) and mine["elapsed_steps"].tolist() == list(range(1, 61))
        assert mine["u"].mean() == pytest.approx(row.u_mean) and mine["gamma"].mean() == pytest.approx(row.gamma_mean)
        active = np.concatenate([p[a] for p, a in zip(mine["token_p_max"], mine["token_active"], strict=True)])
        assert len(active) == 3 * 60 and active.mean() == pytest.approx(row.p_max_mean)
        assert bool(mine["success"].iloc[-1]) == row.success
    analysis = subprocess.run([sys.executable, "-m", "simpler_scale.analyze", str(run), "--out", str(out)],
                              capture_output=True, text=True, timeout=300)
    assert analysis.returncode == 0, analysis.stderr
    assert "run: 2 episodes" in analysis.stdout
    assert (out / "analysis.md").exists() and (out / "uncertainty_over_time.png").exists()
