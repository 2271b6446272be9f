"""One tiny SpatialVLA server for the whole session (starting one imports torch and loads the model: seconds), with an
API key, so every test that needs a server shares it; tests that kill or reconfigure a server start their own."""

from __future__ import annotations

import pytest

from tests.serving.servers import Server


@pytest.fixture(scope="session")
def spatialvla_server():
    server = Server("--policy", "spatialvla", "--checkpoint", "tiny", "--max-batch", "4", "--max-wait-ms", "20",
                    api_key=True)
    yield server
    server.stop()
