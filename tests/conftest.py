"""Shared test helpers: the read-only inputs in ../shared (fixtures, offline assets) and skips when absent, and the
one place that gives every process a test starts the same signals and environment however pytest was started."""

from __future__ import annotations

import os
import re
import shlex
import signal
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SIMPLER_SHARED", REPO.parent / "shared"))


def quickstart_arguments() -> list[str]:
    """The Quickstart's job (``scripts/dev run`` without arguments), read from the script so the tests play exactly
    what the README tells a user to run; without its ``--out``."""
    line = re.search(r"^demo=\((.*)\)$", (REPO / "scripts" / "dev").read_text(), re.MULTILINE).group(1)
    arguments = shlex.split(line)
    out = arguments.index("--out")
    return arguments[:out] + arguments[out + 2:]


def pytest_configure(config):
    """Runs before any test spawns a process. A background job (``… &``, nohup, a CI wrapper) starts with SIGINT
    ignored and every child inherits that (our run rightly honours it), so the Ctrl-C tests would see no Ctrl-C:
    the test process takes back the default handlers, and its children (exec resets a handler, not an ignore)
    start with the default dispositions. The environment names this checkout and its ../shared, whatever the
    working directory, the virtualenv's editable install or a machine's own ``MS_ASSET_DIR``."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    os.environ["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])
    os.environ["SIMPLER_SHARED"] = str(SHARED)
    os.environ.pop("MS_ASSET_DIR", None)  # the tests' assets are ../shared's; tests that need it set it themselves


def shared_path(*parts: str) -> Path:
    """A path inside ../shared, or a skip naming what is missing."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"needs {path} (the read-only ../shared inputs); it is missing on this machine")
    return path


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return shared_path("fixtures")


@pytest.fixture(scope="session")
def bridge_envs():
    """One real env per task, shared by the simulator tests (made in registry order, so the sink scene is built
    after the flat-table ones); every test resets the env it uses."""
    from envs import TASKS, make_env

    shared_path("maniskill-assets")
    made = {name: make_env(name) for name in TASKS}
    yield made
    for env in made.values():
        env.close()


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory) -> Path:
    """The Quickstart's job (``quickstart_arguments``), recorded. Run once per session: the run command's tests and
    the analysis's read the same folder (none changes its episodes)."""
    from simpler_scale.run import main

    out = tmp_path_factory.mktemp("demo") / "run"
    assert main([*quickstart_arguments(), "--out", str(out), "--no-progress"]) == 0
    return out
