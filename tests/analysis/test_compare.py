"""Paired comparison of runs: the interval against published worked examples, the pairing, the CLI and its errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from simpler_scale.analysis.paired import paired_table
from simpler_scale.analysis.runs import AnalysisError, load_run
from simpler_scale.analysis.stats import paired_difference_interval, wilson_interval
from simpler_scale.compare import main
from simpler_scale.results.episodes import ROW_COLUMNS, ResultsStore


@pytest.mark.parametrize(("successes", "n", "lower", "upper"), [
    (81, 263, 0.2553, 0.3662), (15, 148, 0.0624, 0.1605), (0, 20, 0.0, 0.1611), (1, 29, 0.0061, 0.1718),
])
def test_wilson_interval_matches_newcombe_1998_table_i(successes, n, lower, upper):
    """Newcombe (1998), "Two-sided confidence intervals for the single proportion", Stat Med 17:857, method 3."""
    assert wilson_interval(successes, n) == pytest.approx((lower, upper), abs=5e-5)


def test_paired_interval_matches_the_published_worked_example():
    """Fagerland, Lydersen & Laake (2017), Statistical Analysis of Contingency Tables, ch. 8: complete response
    before/after consolidation therapy (Cavo et al. 2012), table [[59, 6], [16, 80]]; Newcombe square-and-add
    estimate −0.0621, 95 % CI −0.1186 to −0.0046."""
    estimate, lower, upper = paired_difference_interval(59, 6, 16, 80)
    assert (estimate, lower, upper) == pytest.approx((-0.0621, -0.1186, -0.0046), abs=5e-5)


def test_paired_interval_is_antisymmetric_and_narrower_than_for_independent_samples():
    estimate, lower, upper = paired_difference_interval(2, 5, 2, 1)
    assert paired_difference_interval(2, 2, 5, 1) == pytest.approx((-estimate, -upper, -lower))
    # mostly concordant pairs (a, d large): φ > 0 shrinks the interval below the φ = 0 (independent) one
    a, b, c, d, n = 40, 3, 1, 40, 84
    _, low, high = paired_difference_interval(a, b, c, d)
    (l1, u1), (l2, u2) = wilson_interval(a + b, n), wilson_interval(a + c, n)
    p1, p2 = (a + b) / n, (a + c) / n
    independent_width = ((p1 - l1) ** 2 + (u2 - p2) ** 2) ** 0.5 + ((p2 - l2) ** 2 + (u1 - p1) ** 2) ** 0.5
    assert high - low < 0.5 * independent_width
    assert all(map(pd.isna, paired_difference_interval(0, 0, 0, 0)))


def episode(task, episode_id, seed, success, method):
    values = dict.fromkeys(ROW_COLUMNS)
    values.update(policy="spatialvla", checkpoint="tiny", method=method, config_hash=method, task=task,
                  episode_id=episode_id, seed=seed, success=success, first_success_step=10 if success else None)
    return values


def write_run(folder, method, outcomes):
    """outcomes: {(task, episode_id, seed): success}."""
    store = ResultsStore(folder)
    for (task, episode_id, seed), success in outcomes.items():
        store.append(episode(task, episode_id, seed, success, method))
    return folder


@pytest.fixture
def runs(tmp_path):
    """Baseline vs SCALE. carrot eps 0-9: baseline wins {0-3}, scale wins {2-8} → a=2, b=5, c=2, d=1.
    spoon eps 0-3: baseline {0, 1}, scale {0-3} → a=2, b=2, c=0, d=0. Unmatched: carrot 10 (baseline only),
    spoon 4 and carrot 0 seed 1 (scale only)."""
    baseline = {("carrot", e, 0): e < 4 for e in range(11)} | {("spoon", e, 0): e < 2 for e in range(4)}
    scale = {("carrot", e, 0): 2 <= e <= 8 for e in range(10)} | {("spoon", e, 0): True for e in range(5)}
    scale[("carrot", 0, 1)] = False
    return write_run(tmp_path / "greedy", "greedy", baseline), write_run(tmp_path / "scale", "scale", scale)


def test_paired_table_counts_and_differences(runs):
    baseline, scale = load_run(runs[0]), load_run(runs[1])
    table, only_baseline, only_run = paired_table(baseline, scale)
    assert (only_baseline, only_run) == (1, 2)
    table = table.set_index("task")
    assert list(table.index) == ["spoon", "carrot", "all"]
    expected = {"carrot": (10, 40.0, 70.0, 30.0, 5, 2, (2, 5, 2, 1)),
                "spoon": (4, 50.0, 100.0, 50.0, 2, 0, (2, 2, 0, 0)),
                "all": (14, 300 / 7, 1100 / 14, 500 / 14, 7, 2, (4, 7, 2, 1))}
    for task, (pairs, base_rate, run_rate, difference, run_only, base_only, cells) in expected.items():
        got = table.loc[task]
        assert (got.pairs, got.only_run_succeeds, got.only_baseline_succeeds) == (pairs, run_only, base_only)
        assert (got.baseline_rate, got.run_rate, got.difference) == pytest.approx((base_rate, run_rate, difference))
        _, lower, upper = paired_difference_interval(*cells)
        assert (got.ci_low, got.ci_high) == pytest.approx((100 * lower, 100 * upper))


def test_pairing_reproduces_the_published_example_end_to_end(tmp_path):
    """The Cavo et al. table as two runs over 161 matched episodes: run − baseline = −6.21 pp [−11.86, −0.46]."""
    run = {("cube", e, 0): e < 65 for e in range(161)}  # 59 both + 6 run-only
    baseline = {("cube", e, 0): e < 59 or 65 <= e < 81 for e in range(161)}  # 59 both + 16 baseline-only
    table, _, _ = paired_table(load_run(write_run(tmp_path / "b", "greedy", baseline)),
                               load_run(write_run(tmp_path / "r", "scale", run)))
    cube = table.set_index("task").loc["cube"]
    assert (cube.difference, cube.ci_low, cube.ci_high) == pytest.approx((-6.21, -11.86, -0.46), abs=5e-3)


def test_cli_writes_the_report_table_and_chart(runs, tmp_path, capsys):
    out = tmp_path / "comparison"
    assert main([str(runs[0]), str(runs[1]), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    report = (out / "compare.md").read_text()
    assert printed.strip() == report.strip()
    assert "| run | policy | checkpoint | method | seeds | episodes | spoon | carrot | average |" in report
    assert "| greedy | spatialvla | tiny | greedy | 1 | 15 | 50.0 | 36.4 | 43.2 |" in report
    _, low, high = paired_difference_interval(2, 5, 2, 1)
    assert f"| carrot | 10 | 40.0 | 70.0 | +30.0 | [{100 * low:+.1f}, {100 * high:+.1f}] | 5 / 2 |" in report
    assert "Unmatched episodes, excluded: 1 only in greedy, 2 only in scale." in report
    csv = pd.read_csv(out / "compare.csv")
    assert list(csv["task"]) == ["spoon", "carrot", "all"] and csv["difference"].tolist()[0] == pytest.approx(50.0)
    assert (out / "compare.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_defaults_to_a_folder_in_the_baseline_run(runs):
    assert main([str(runs[0]), str(runs[1])]) == 0
    assert (runs[0] / "compare" / "compare.png").exists()


def test_duplicate_episode_keys_in_one_run_are_refused(tmp_path):
    folder = write_run(tmp_path / "mixed", "greedy", {("carrot", 0, 0): True})
    ResultsStore(folder).append(episode("carrot", 0, 0, False, "scale"))
    with pytest.raises(AnalysisError, match="one method per run folder"):
        load_run(folder)


@pytest.mark.parametrize("case", ["missing", "no results", "empty results"])
def test_bad_run_folders_exit_2_with_a_message_and_no_traceback(tmp_path, case):
    folder = tmp_path / "run"
    if case != "missing":
        folder.mkdir()
    if case == "empty results":
        (folder / "episodes.jsonl").write_text("")
    result = subprocess.run([sys.executable, "-m", "simpler_scale.compare", str(folder)], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.startswith("error: ") and str(folder) in result.stderr
    assert "Traceback" not in result.stderr


def run_compare_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "simpler_scale.compare", *map(str, args)], capture_output=True,
                          text=True, timeout=120)


def test_runs_without_common_episodes_are_said_to_be_incomparable(tmp_path):
    baseline = write_run(tmp_path / "a", "greedy", {("carrot", e, 0): e < 2 for e in range(4)})
    other = write_run(tmp_path / "b", "scale", {("carrot", e, 1): True for e in range(4)})  # another seed
    result = run_compare_cli(baseline, other, "--out", tmp_path / "out")
    assert result.returncode == 0, result.stderr
    assert "warning: b has no episode in common with the baseline a" in result.stderr
    assert "| all | 0 |" not in result.stdout and "No paired episodes: nothing to compare." in result.stdout
    assert f"wrote {tmp_path / 'out' / 'compare.md'}" in result.stderr
    assert (tmp_path / "out" / "compare.png").exists()


def test_different_task_sets_average_over_the_common_tasks_only_and_plot(tmp_path):
    """spoon is only in the baseline (and all its episodes succeed: a rate of exactly 100 % used to give a
    negative Wilson error bar and crash the plot after the tables were written)."""
    baseline = write_run(tmp_path / "a", "greedy", {("carrot", e, 0): e < 1 for e in range(4)}
                         | {("spoon", e, 0): True for e in range(4)})
    other = write_run(tmp_path / "b", "scale", {("carrot", e, 0): e < 3 for e in range(4)})
    result = run_compare_cli(baseline, other, "--out", tmp_path / "out")
    assert result.returncode == 0, result.stderr
    assert "warning: the runs cover different tasks" in result.stderr and "spoon (only in a)" in result.stderr
    report = (tmp_path / "out" / "compare.md").read_text()
    assert "## Runs (common tasks only: carrot)" in report
    assert "| a | spatialvla | tiny | greedy | 1 | 4 | 25.0 | 25.0 |" in report  # average over carrot alone
    assert "| all (common tasks) | 4 | 25.0 | 75.0 | +50.0 |" in report
    assert (tmp_path / "out" / "compare.png").read_bytes()[:4] == b"\x89PNG"


def test_wilson_bounds_never_cross_the_rate():
    for n in range(1, 60):
        for successes in (0, n):
            low, high = wilson_interval(successes, n)
            assert low <= successes / n <= high


def _read_only_folder(tmp_path):
    folder = tmp_path / "locked"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        (folder / "probe").touch()  # root ignores permissions: fall back to a read-only file system
    except OSError:
        return folder
    (folder / "probe").unlink()
    if Path("/sys").is_dir() and _cannot_create(Path("/sys")):
        return Path("/sys")
    pytest.skip("no read-only folder to test with (running as root without a read-only /sys)")


def _cannot_create(folder: Path) -> bool:
    try:
        (folder / "simpler-scale-probe").mkdir()
    except OSError:
        return True
    (folder / "simpler-scale-probe").rmdir()
    return False


@pytest.mark.parametrize("case", ["existing file", "read-only parent"])
def test_an_unusable_out_exits_2_with_one_line(runs, tmp_path, case):
    if case == "existing file":
        out = tmp_path / "taken"
        out.write_text("mine")
    else:
        out = _read_only_folder(tmp_path) / "comparison"
    result = run_compare_cli(runs[0], runs[1], "--out", out)
    assert result.returncode == 2
    assert result.stderr.startswith(f"error: --out {out}") and len(result.stderr.strip().splitlines()) == 1
    assert "Traceback" not in result.stderr
    if case == "existing file":
        assert out.read_text() == "mine"
