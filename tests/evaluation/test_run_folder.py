"""The run folder's writer lock (a live holder refuses, a dead one's lock is taken over), the covered episode plan
and the refusal that names what changed. No simulator: these are plain files and processes."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

import envs
from simpler_scale.evaluation.config import resolve
from simpler_scale.evaluation.run_folder import RunFolderError, RunLock, check_compatible, claim, covered_plan

HOLD_LOCK = "import signal, sys; from pathlib import Path; from simpler_scale.evaluation.run_folder import RunLock; " \
            "lock = RunLock(Path(sys.argv[1])).acquire(); print('locked', flush=True); signal.pause()"


def _holder(run_dir: Path) -> subprocess.Popen:
    process = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(run_dir)], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "locked"
    return process


def test_a_live_holder_refuses_a_second_writer_naming_pid_and_host(tmp_path):
    holder = _holder(tmp_path)
    try:
        with pytest.raises(RunFolderError, match=f"pid {holder.pid} on host {socket.gethostname()}"):
            RunLock(tmp_path).acquire()
    finally:
        holder.kill()
        holder.wait()


def test_the_lock_of_a_dead_process_is_taken_over(tmp_path):
    holder = _holder(tmp_path)
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait()
    with RunLock(tmp_path) as lock:
        assert f'"pid": {os.getpid()}' in lock.path.read_text()
    RunLock(tmp_path).acquire().release()


def _config(*overrides: str) -> dict:
    return resolve("scripted", overrides=list(overrides))


def test_covered_plan_is_the_union_of_every_invocation():
    first = _config("tasks=carrot", "episodes=0:3", "seeds=0")
    assert covered_plan(None, first, envs.parse_episodes, envs.get_task) == {
        "tasks": ["carrot"], "episodes": "0:3", "seeds": [0]}
    narrower = _config("tasks=carrot", "episodes=0:1", "seeds=1")
    assert covered_plan(first, narrower, envs.parse_episodes, envs.get_task) == {
        "tasks": ["carrot"], "episodes": "0:3", "seeds": [0, 1]}
    apart = _config("tasks=carrot", "episodes=5")
    assert covered_plan(first, apart, envs.parse_episodes, envs.get_task)["episodes"] == "0,1,2,5"
    eggplant = _config("tasks=eggplant", "episodes=40:42")
    assert covered_plan(first, eggplant, envs.parse_episodes, envs.get_task) == {
        "tasks": ["carrot", "eggplant"], "episodes": "all", "seeds": [0]}


def test_another_configuration_is_refused_naming_the_settings_that_differ(tmp_path):
    old, new = _config(), _config("scale.alpha=0.5", "env.render_backend=gpu")
    claim(tmp_path, old, "hash-old", covered_plan(None, old, envs.parse_episodes, envs.get_task))
    with pytest.raises(RunFolderError) as refusal:
        check_compatible(tmp_path, new, "hash-new", finished_episodes=2)
    assert "method_params.alpha: 0.8 → 0.5" in str(refusal.value)
    assert "env.render_backend: 'cpu' → 'gpu'" in str(refusal.value)
    assert "holds 2 episode(s)" in str(refusal.value)
    assert check_compatible(tmp_path, new, "hash-new", finished_episodes=0) is None  # nothing finished: re-claimable
    assert check_compatible(tmp_path, old, "hash-old", finished_episodes=2)["config_hash"] == "hash-old"
