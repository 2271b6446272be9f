"""Every process a test starts gets the default signal dispositions and this checkout's environment, however pytest
itself was started: here as a background job or nohup starts it, with SIGINT and SIGTERM ignored and blocked,
with no PYTHONPATH and a machine's own MS_ASSET_DIR (tests/conftest.py's ``pytest_configure``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from tests.conftest import REPO, SHARED

# A fresh interpreter that starts pytest the way a background job does: the ignores and the mask survive exec.
LAUNCH = """
import os, signal, sys
for signum in (signal.SIGINT, signal.SIGTERM):
    signal.signal(signum, signal.SIG_IGN)
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
os.execv(sys.executable, [sys.executable, "-m", "pytest", *sys.argv[1:]])
"""

SPAWNING_TEST = '''
import json, os, signal, subprocess, sys

CHILD = """
import json, os, signal
print(json.dumps({
    "SIGINT": signal.getsignal(signal.SIGINT) is signal.default_int_handler,  # Python's own, over SIG_DFL
    "SIGTERM": signal.getsignal(signal.SIGTERM) == signal.SIG_DFL,
    "blocked": sorted(signal.pthread_sigmask(signal.SIG_BLOCK, []) & {signal.SIGINT, signal.SIGTERM}),
    "PYTHONPATH": os.environ.get("PYTHONPATH"),
    "SIMPLER_SHARED": os.environ.get("SIMPLER_SHARED"),
    "MS_ASSET_DIR": os.environ.get("MS_ASSET_DIR"),
}))
"""


def test_report_what_a_child_starts_with():
    done = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    print("CHILD " + done.stdout.strip())
'''


def test_a_child_of_a_test_starts_with_the_default_signals_and_this_checkout(tmp_path):
    (tmp_path / "test_spawning.py").write_text(SPAWNING_TEST)
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    env["MS_ASSET_DIR"] = str(tmp_path / "this-machine-only")
    done = subprocess.run([sys.executable, "-c", LAUNCH, "-q", "-s", "-p", "no:cacheprovider", "-p", "tests.conftest",
                           "--rootdir", str(tmp_path), str(tmp_path / "test_spawning.py")],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    [line] = [line for line in done.stdout.splitlines() if line.startswith("CHILD ")]
    child = json.loads(line.removeprefix("CHILD "))
    assert child == {"SIGINT": True, "SIGTERM": True, "blocked": [], "PYTHONPATH": str(REPO),
                     "SIMPLER_SHARED": str(SHARED), "MS_ASSET_DIR": None}
