"""``scripts/setup.sh``'s choice of torch build (``SIMPLER_TORCH``) and its ``--dry-run``, under stub programs.

The venv's python is a stub that logs its arguments (and answers pip's resolution probe with ``STUB_SERVES_CPU``),
``nvidia-smi`` a stub that reports ``STUB_DRIVER``; so nothing is installed and each run takes milliseconds.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SETUP = REPO / "scripts" / "setup.sh"
TORCH = "2.13.0"

STUB_PYTHON = """#!/usr/bin/env bash
echo "$*" >>"$STUB_LOG"
if [ "$1 $2 $3 $4" = "-m pip install --dry-run" ]; then exit "$((1 - ${STUB_SERVES_CPU:-1}))"; fi
"""
STUB_NVIDIA_SMI = """#!/usr/bin/env bash
[ -n "${STUB_DRIVER:-}" ] || exit 9
case "$*" in -L) echo "GPU 0: NVIDIA H100" ;; *) echo "$STUB_DRIVER" ;; esac
"""

proc_driver = Path("/proc/driver/nvidia/version").exists()


def _stub(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    path.chmod(0o755)


@pytest.fixture
def machine(tmp_path):
    """run(*args, torch=..., driver=..., serves_cpu=...) -> (rc, stdout, stderr, logged python calls)."""
    venv, log, bin_dir = tmp_path / "venv", tmp_path / "calls.log", tmp_path / "bin"
    _stub(venv / "bin" / "python", STUB_PYTHON)
    _stub(bin_dir / "nvidia-smi", STUB_NVIDIA_SMI)

    def run(*args: str, torch: str | None = "auto", driver: str | None = None, serves_cpu: bool = True):
        log.write_text("")
        env = {**os.environ, "SIMPLER_VENV": str(venv), "SIMPLER_SKIP_VULKAN": "1", "STUB_LOG": str(log),
               "STUB_SERVES_CPU": str(int(serves_cpu)), "STUB_DRIVER": driver or "",
               "PATH": f"{bin_dir}:{os.environ['PATH']}"}
        env.pop("SIMPLER_TORCH", None)
        if torch is not None:
            env["SIMPLER_TORCH"] = torch
        done = subprocess.run(["bash", str(SETUP), *args], env=env, capture_output=True, text=True, timeout=60)
        return done.returncode, done.stdout, done.stderr, log.read_text().splitlines()

    run.venv = venv
    return run


def _installs(stdout: str) -> list[str]:
    return [line for line in stdout.splitlines() if line.startswith("+ ") and " install " in line]


@pytest.mark.parametrize(("torch", "driver", "serves_cpu", "expected"), [
    ("cpu", None, True, f"install -q torch=={TORCH}+cpu"),
    ("cpu", None, False, f"install -q torch=={TORCH}+cpu --extra-index-url https://download.pytorch.org/whl/cpu"),
    ("cuda", "580.65.06", True, f"install -q torch==={TORCH}"),
    ("auto", "580.65.06", True, f"install -q torch==={TORCH}"),
    pytest.param("auto", None, True, f"install -q torch=={TORCH}+cpu",
                 marks=pytest.mark.skipif(proc_driver, reason="this machine has an NVIDIA driver")),
])
def test_dry_run_prints_the_torch_build_and_installs_nothing(machine, torch, driver, serves_cpu, expected):
    rc, stdout, stderr, calls = machine("--dry-run", torch=torch, driver=driver, serves_cpu=serves_cpu)
    assert rc == 0, stderr
    installs = _installs(stdout)
    assert len(installs) == 3, stdout  # pip itself, torch, the project
    assert installs[1].endswith(expected), installs
    assert installs[2].endswith(f"-c {REPO}/requirements.lock -e {REPO}\\[dev\\,ray\\,openpi\\]"), installs
    assert all(call.startswith("-m pip install --dry-run") for call in calls), calls  # only the probe ran
    assert not (machine.venv / ".installed").exists()


def test_an_old_driver_is_warned_about(machine):
    rc, stdout, stderr, _ = machine("--dry-run", torch="cuda", driver="575.51.03")
    assert rc == 0 and "driver 575 < 580" in stderr and _installs(stdout)[1].endswith(f"torch==={TORCH}")


def test_a_bad_choice_or_argument_is_refused(machine):
    rc, _, stderr, calls = machine("--dry-run", torch="rocm")
    assert rc == 2 and "SIMPLER_TORCH = 'rocm': must be auto, cpu or cuda" in stderr and not calls
    assert machine("--bogus")[0] == 2


def test_the_stamp_skips_a_second_run_and_a_build_change_reinstalls(machine):
    rc, _, stderr, calls = machine(torch="cpu")
    assert rc == 0, stderr
    assert f"-m pip install -q torch=={TORCH}+cpu" in calls and (machine.venv / ".installed").exists()
    rc, stdout, _, calls = machine(torch="cpu")
    assert rc == 0 and calls == [] and stdout == ""
    rc, stdout, stderr, _ = machine("--dry-run", torch="cpu")
    assert rc == 0 and "up to date" in stderr and not _installs(stdout)
    _, _, _, calls = machine(torch="cuda", driver="580.65.06")
    assert f"-m pip install -q torch==={TORCH}" in calls


def test_the_lock_pins_the_version_that_matches_both_builds():
    pins = [line for line in (REPO / "requirements.lock").read_text().splitlines() if line.startswith("torch==")]
    assert pins == [f"torch=={TORCH}"]


@pytest.mark.skipif(not Path("/opt/wheels").is_dir(), reason="needs this machine's local wheel folder")
def test_this_machines_pip_serves_the_cpu_build(tmp_path):
    """The real probe: here the local wheel folder serves the +cpu build, so no extra index is needed."""
    env = {**os.environ, "SIMPLER_VENV": str(tmp_path / "none"), "SIMPLER_SKIP_VULKAN": "1", "SIMPLER_TORCH": "cpu"}
    done = subprocess.run(["bash", str(SETUP), "--dry-run"], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert _installs(done.stdout)[1].endswith(f"torch=={TORCH}+cpu")
    assert not (tmp_path / "none").exists()
