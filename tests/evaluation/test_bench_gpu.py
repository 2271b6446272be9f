"""``python -m simpler_scale.bench gpu`` without a GPU: it lists its checks and exits 0; its runner reports a check
that overruns or fails and still runs the next; its report files (issue 18). The checks themselves need CUDA."""

from __future__ import annotations

import json
import subprocess
import sys

import torch

from simpler_scale.bench import bench_gpu
from simpler_scale.bench.__main__ import benchmarks
from simpler_scale.bench.__main__ import main as bench_main


def test_without_cuda_it_lists_the_checks_and_exits_0(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert bench_gpu.main(["--out", str(tmp_path / "out"), "--budget", "ray=5"]) == 0
    printed = capsys.readouterr().out
    assert all(name in printed for name in bench_gpu.CHECKS) and "budget    5 s" in printed
    assert not (tmp_path / "out").exists()
    assert sum(budget for _, budget in bench_gpu.CHECKS.values()) <= 8 * 60
    assert "gpu" in benchmarks()


def test_the_command_line_without_cuda(tmp_path):
    if torch.cuda.is_available():
        return
    done = subprocess.run([sys.executable, "-m", "simpler_scale.bench", "gpu", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "preflight" in done.stdout, done.stderr


def test_bad_arguments_exit_2(tmp_path, capsys):
    for arguments, message in ((["--only", "nope"], "unknown check(s) nope"),
                               (["--budget", "ray=soon"], "--budget takes NAME=SECONDS")):
        assert bench_main(["gpu", "--out", str(tmp_path), *arguments]) == 2
        stderr = capsys.readouterr().err
        assert stderr.startswith("error: ") and message in stderr and stderr.count("\n") == 1


def test_an_overrun_and_a_failure_are_reported_and_the_next_check_runs(tmp_path):
    sleeper = [sys.executable, "-c", "import time; time.sleep(30)"]
    crasher = [sys.executable, "-c", "raise RuntimeError('CUDA error: out of memory')"]
    rows = [bench_gpu.run_one("ray", tmp_path, 1, sleeper), bench_gpu.run_one("policies", tmp_path, 30, crasher)]
    assert [row["status"] for row in rows] == ["overran", "failed"]
    assert "budget of 1 s" in rows[0]["error"] and "CUDA error: out of memory" in rows[1]["error"]
    assert rows[0]["seconds"] < 20


def test_a_check_subprocess_hands_back_its_figures(tmp_path, monkeypatch):
    result = tmp_path / "result.json"
    script = f"import json; open({str(result)!r}, 'w').write(json.dumps({{'figure': 1.5}}))"
    row = bench_gpu.run_one("preflight", tmp_path, 60, [sys.executable, "-c", script])
    assert row["status"] == "failed"  # the runner reads its own scratch file, not this one: nothing claimed ok
    monkeypatch.setitem(bench_gpu.CHECKS, "preflight", (lambda out: {"figure": 1.5}, 30))
    assert bench_gpu.main(["--out", str(tmp_path / "o"), "--only", "preflight", "--result", str(result)]) == 0
    assert json.loads(result.read_text()) == {"figure": 1.5}


def test_the_report_files(tmp_path):
    rows = [{"name": "preflight", "status": "ok", "error": None, "figures": {"device": "H100"}, "seconds": 1.0},
            {"name": "ray", "status": "failed", "error": "a | b", "figures": {}, "seconds": 2.0}]
    bench_gpu.write_report(tmp_path, {"torch cuda": "13.0"}, rows)
    assert json.loads((tmp_path / bench_gpu.RESULT_JSON).read_text())["checks"] == rows
    markdown = (tmp_path / bench_gpu.RESULT_MARKDOWN).read_text()
    assert "- torch cuda: 13.0" in markdown and "| preflight | ok | 1.0 |" in markdown and "| ray | failed |" in markdown
    assert "a / b" in markdown  # a pipe in an error does not break the table
