"""The wheel ships what the code reads at run time, code and configs only (no weights, logs or data: the trained
checkpoints live in the repository's top-level ``checkpoints/``), and building it (or the editable install) warns
about nothing. The tracked tree keeps weights and logs out of the packages and stays small enough to clone for the
Quickstart.

The build runs on a copy of the checkout, so a stale ``build/`` or ``*.egg-info`` cannot add or hide a file. The
import check runs in a fresh interpreter whose only project code is the unzipped wheel: not the checkout, not the
virtualenv's editable install of the repository.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path, PurePosixPath

import pytest

REPO = Path(__file__).resolve().parents[1]
SHIPPED = ("simpler_scale", "envs", "policies", "configs")
"""The top-level packages of the wheel; every ``.py`` and ``.yaml`` under them is read at run time."""
SHIPPED_SUFFIXES = {".py", ".yaml"}
"""What the wheel holds: code and configs."""
CHECKPOINTS = REPO / "checkpoints"
"""The trained checkpoints: in the repository, not in the wheel."""
WEIGHTS_AND_LOGS = ("*.safetensors", "*.jsonl")
TRACKED_LIMIT = 10 * 10**6
"""Bytes the tracked tree may hold outside ``checkpoints/``: what a clone for the Quickstart fetches."""
NOT_COPIED = (".git", ".venv", "build", "*.egg-info", "__pycache__", "runs", "shared", ".*cache", ".hypothesis")
EDITABLE_NOTICE = "Editable installation."
"""Setuptools' notice on every editable install, whatever the configuration (scripts/setup.sh silences it)."""

BUILD = """
import json, sys, warnings
from setuptools import build_meta
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    name = getattr(build_meta, sys.argv[1])(sys.argv[2])
# pip shows a backend's UserWarnings (setuptools' included) at every verbosity, -q too
print(json.dumps({"name": name, "warnings": [str(w.message) for w in caught if issubclass(w.category, UserWarning)]}))
"""

IMPORTS = """
import json, sys
from importlib import resources
import envs.tasks, policies.random_weights, policies.spatialvla.configuration
import simpler_scale.core.methods, simpler_scale.results.summary
from simpler_scale.evaluation import config
project = [m for name, m in sys.modules.items() if name.split(".")[0] in {"simpler_scale", "envs", "policies", "configs"}]
print(json.dumps({
    "policies": config.available_policies(),
    "resolved": config.resolve("scripted")["policy"],
    "architecture": sorted(policies.random_weights.architecture("spatialvla-4b-224")),
    "configs": str(resources.files("configs")),
    "files": sorted({p for m in project for p in [getattr(m, "__file__", None), *getattr(m, "__path__", [])] if p}),
}))
"""


def build(hook: str, source: Path, out: Path) -> tuple[Path, list[str]]:
    """Runs a PEP 517 hook of setuptools on ``source``: the built wheel and the warnings it raised."""
    done = subprocess.run([sys.executable, "-c", BUILD, hook, str(out)], cwd=source, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, f"{hook} failed:\n{done.stdout}\n{done.stderr}"
    result = json.loads(done.stdout.strip().splitlines()[-1])
    return out / result["name"], result["warnings"]


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    copy = tmp_path_factory.mktemp("source") / "simpler-scale"
    shutil.copytree(REPO, copy, ignore=shutil.ignore_patterns(*NOT_COPIED))
    return copy


@pytest.fixture(scope="module")
def wheel(source, tmp_path_factory) -> tuple[Path, list[str]]:
    return build("build_wheel", source, tmp_path_factory.mktemp("wheel"))


def test_the_wheel_builds_without_a_warning(wheel):
    _, warnings = wheel
    assert warnings == [], "building the wheel warns (fix [tool.setuptools] in pyproject.toml):\n" + "\n".join(warnings)


def test_the_editable_install_warns_about_nothing_but_being_editable(source, tmp_path):
    _, warnings = build("build_editable", source, tmp_path)
    unexpected = [text for text in warnings if not text.startswith(EDITABLE_NOTICE)]
    assert unexpected == [], "the editable build warns (fix [tool.setuptools] in pyproject.toml):\n" + "\n".join(unexpected)


def test_the_wheel_holds_every_module_and_data_file_and_nothing_else(wheel):
    path, _ = wheel
    names = set(zipfile.ZipFile(path).namelist())
    expected = {p.relative_to(REPO).as_posix() for top in SHIPPED for p in (REPO / top).rglob("*")
                if p.suffix in {".py", ".yaml"} and "__pycache__" not in p.parts}
    assert sorted(expected - names) == [], "the wheel lacks these files"
    tops = {name.split("/")[0] for name in names if not name.split("/")[0].endswith(".dist-info")}
    assert tops == set(SHIPPED), f"the wheel's top-level entries are {sorted(tops)}, expected {sorted(SHIPPED)}"


def test_the_wheel_ships_code_and_configs_only(wheel):
    path, _ = wheel
    files = [PurePosixPath(name) for name in zipfile.ZipFile(path).namelist()
             if not name.endswith("/") and not name.split("/")[0].endswith(".dist-info")]
    others = [str(f) for f in files if f.suffix not in SHIPPED_SUFFIXES]
    assert others == [], "the wheel ships more than code and configs"
    assert [str(f) for f in files if any(f.match(pattern) for pattern in WEIGHTS_AND_LOGS)] == []
    shipped_checkpoints = {"checkpoints", *(p.name for p in CHECKPOINTS.iterdir() if p.is_dir())}
    assert [str(f) for f in files if shipped_checkpoints & set(f.parts[:-1])] == [], "the wheel ships a checkpoint"


def tracked_files() -> list[PurePosixPath]:
    """``git ls-files`` of this checkout; skips where the tests do not run from a git checkout of the repository."""
    if shutil.which("git") is None:
        pytest.skip("no git on this machine")
    top = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--show-toplevel"], capture_output=True, text=True,
                         timeout=60)
    if top.returncode != 0 or Path(top.stdout.strip()).resolve() != REPO:
        pytest.skip(f"{REPO} is not a git checkout ({top.stderr.strip() or top.stdout.strip()})")
    listed = subprocess.run(["git", "-C", str(REPO), "ls-files", "-z"], capture_output=True, text=True, timeout=60)
    assert listed.returncode == 0, listed.stderr
    return [PurePosixPath(name) for name in listed.stdout.split("\0") if name]


def test_no_weights_or_logs_are_tracked_inside_the_packages():
    inside = [str(f) for f in tracked_files() if f.parts[0] in ("simpler_scale", "envs", "policies")
              and any(f.match(pattern) for pattern in WEIGHTS_AND_LOGS)]
    assert inside == [], "weights and logs belong in checkpoints/ (or docs/ for logs), not in the packages"


def test_the_tracked_tree_outside_checkpoints_is_small():
    sizes = {str(f): (REPO / f).stat().st_size for f in tracked_files()
             if f.parts[0] != CHECKPOINTS.name and (REPO / f).is_file()}
    largest = sorted(sizes, key=sizes.get, reverse=True)[:5]
    assert sum(sizes.values()) < TRACKED_LIMIT, f"the tracked tree outside checkpoints/ holds " \
        f"{sum(sizes.values()) / 1e6:.1f} MB (limit {TRACKED_LIMIT / 1e6:.0f} MB); the largest: {largest}"


@pytest.mark.slow  # a fresh interpreter imports torch: 6 to 12 s on two busy cores
def test_the_installed_wheel_imports_and_reads_its_configs(wheel, tmp_path):
    path, _ = wheel
    site = tmp_path / "site"
    zipfile.ZipFile(path).extractall(site)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    # -P: no cwd on sys.path; PYTHONPATH puts the wheel ahead of site-packages (and the editable finder behind them)
    env = {**os.environ, "PYTHONPATH": str(site)}
    done = subprocess.run([sys.executable, "-P", "-c", IMPORTS], cwd=elsewhere, env=env, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, f"importing from the wheel failed:\n{done.stderr}"
    found = json.loads(done.stdout.strip().splitlines()[-1])
    assert found["policies"] == sorted(p.stem for p in (REPO / "configs").glob("*.yaml") if p.stem != "defaults")
    assert {"pi0fast", "remote", "scripted", "spatialvla"} <= set(found["policies"])
    assert found["resolved"] == "scripted"
    assert found["architecture"] == ["config", "published_total_bytes"]
    assert Path(found["configs"]).is_relative_to(site)
    outside = [file for file in found["files"] if not Path(file).is_relative_to(site)]
    assert outside == [], "these project modules were not imported from the wheel"
