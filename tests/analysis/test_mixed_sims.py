"""Runs of the CPU sim and the GPU sim meet: ``compare`` and the sweep's tables warn and label each row's sim, and
never pool them (issue 18: the GPU sim's one-step IK makes it another benchmark)."""

from __future__ import annotations

import yaml

from simpler_scale.analysis.paired import compare
from simpler_scale.analysis.runs import MIXED_SIMS_WARNING, load_run, sim_of
from simpler_scale.analysis.sweep_tables import sweep_deltas, sweep_table, table_markdown
from tests.analysis.test_compare import write_run

OUTCOMES = {("carrot", e, 0): e % 2 == 0 for e in range(4)}


def _run(folder, method, sim):
    write_run(folder, method, OUTCOMES)
    if sim is not None:
        (folder / "config.yaml").write_text(yaml.safe_dump({"env": {"sim_backend": sim, "render_backend": "gpu"}}))
    return folder


def test_the_sim_is_read_from_the_run_folders_config(tmp_path):
    assert [sim_of(_run(tmp_path / s, "greedy", s)) for s in ("cpu", "gpu", "cuda")] == ["cpu", "gpu", "gpu"]
    assert load_run(_run(tmp_path / "old", "greedy", None)).sim == "cpu"  # no config.yaml: the default


def test_compare_warns_and_labels_mixed_sims(tmp_path):
    cpu, gpu = _run(tmp_path / "cpu", "greedy", "cpu"), _run(tmp_path / "gpu", "scale", "gpu")
    warnings = []
    report = compare([cpu, gpu], tmp_path / "out", warn=warnings.append)
    assert MIXED_SIMS_WARNING in warnings and MIXED_SIMS_WARNING in report
    assert "| sim |" in report.replace("| run | sim |", "| sim |") and "[gpu sim vs cpu sim]" in report
    same = compare([cpu, _run(tmp_path / "cpu2", "scale", "cpu")], tmp_path / "out2", warn=warnings.append)
    assert MIXED_SIMS_WARNING not in same and "sim" not in same.split("\n")[2]


def test_sweep_tables_warn_and_label_mixed_sims(tmp_path):
    entries = [("tiny", "greedy", _run(tmp_path / "g", "greedy", "cpu")),
               ("tiny", "scale", _run(tmp_path / "s", "scale", "gpu"))]
    table = sweep_table(entries)
    assert list(table["sim"]) == ["cpu", "gpu"] and len(table) == 2  # one row per run: nothing pooled
    markdown = table_markdown(table)
    assert markdown.startswith(f"warning: {MIXED_SIMS_WARNING}") and "| model | method | sim |" in markdown
    assert [method for _, method, _ in sweep_deltas(entries)] == ["scale [gpu sim vs cpu sim]"]
    alone = table_markdown(sweep_table(entries[:1]))
    assert "warning" not in alone and "| sim |" not in alone
