"""One small real demonstration dataset (the scripted expert on a held-out carrot layout), shared by these tests."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from simpler_scale.imitation.demos import DemoSettings, generate
from tests.conftest import shared_path

SETTINGS = DemoSettings(tasks=("carrot",), episodes=1, noise=0.4, noise_share=0.3, image_size=112, seed=0)


@pytest.fixture(scope="session")
def demo_folder(tmp_path_factory, monkeypatch_session_assets):
    folder = tmp_path_factory.mktemp("demos")
    made = list(generate(folder, SETTINGS, workers=1))
    assert made == [("carrot", 0, 1, made[0][3])]  # the one demonstration succeeded and was kept
    return folder


@pytest.fixture(scope="session")
def monkeypatch_session_assets():
    """The worker builds its env with ``make_env``, which finds the offline assets through SIMPLER_SHARED."""
    shared_path("maniskill-assets")


def refusal(main: Callable[[list[str]], int], argv: list[str], capsys) -> tuple[int, str]:
    """A command's ``main(argv)`` in this process (no interpreter and torch started per refused setting): its exit
    code, argparse's ``SystemExit`` included, and what it wrote to stderr."""
    try:
        code = main(argv)
    except SystemExit as exited:
        code = exited.code
    return code, capsys.readouterr().err.strip()
