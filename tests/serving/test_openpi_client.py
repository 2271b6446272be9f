"""The real, unmodified ``openpi-client`` (PyPI 0.1.2) drives ``serve``. It pins numpy<2, so it lives in a small venv
of its own with pinned versions, made on first use (PyPI needed then) beside the project's venv and reused: a rerun
costs seconds. Its client modules import only msgpack, numpy, websockets and typing_extensions, so those are all it
gets (``--no-deps``: the package also declares dm-tree and pillow, which ``WebsocketClientPolicy`` never imports)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.serving.servers import API_KEY

OPENPI_CLIENT = ("openpi-client==0.1.2", "numpy==1.26.4", "msgpack==1.2.4", "websockets==17.4",
                 "typing_extensions==4.16.0")

CLIENT = """
import json, sys
import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy

policy = WebsocketClientPolicy("127.0.0.1", int(sys.argv[1]), api_key=sys.argv[2])
metadata = policy.get_server_metadata()
request = {"observation/image": np.zeros((480, 640, 3), np.uint8), "observation/state": np.zeros(8, np.float32),
           "prompt": "put carrot on plate"}
first = policy.infer(request)
try:
    policy.infer({"prompt": "put carrot on plate"})
    error = None
except RuntimeError as refused:
    error = str(refused)
second = policy.infer({**request, "observation/image": np.full((480, 640, 3), 255, np.uint8)})
print(json.dumps({"numpy": np.__version__, "shape": list(first["actions"].shape), "dtype": str(first["actions"].dtype),
                  "second": list(second["actions"].shape), "capabilities": metadata["capabilities"],
                  "timing": sorted(first["server_timing"]), "error": error}))
"""


@pytest.fixture(scope="session")
def openpi_client_python() -> Path:
    venv = Path(os.environ.get("SIMPLER_OPENPI_CLIENT_VENV", Path(sys.prefix) / "openpi-client"))
    python, stamp, want = venv / "bin" / "python", venv / ".installed", "\n".join(OPENPI_CLIENT)
    if not (stamp.exists() and stamp.read_text() == want and python.exists()):
        shutil.rmtree(venv, ignore_errors=True)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, capture_output=True, timeout=300)
        done = subprocess.run([str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", "--no-deps",
                               *OPENPI_CLIENT], capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, f"installing the pinned openpi-client failed (PyPI is needed once):\n{done.stderr}"
        stamp.write_text(want)
    return python


@pytest.mark.slow
def test_the_real_openpi_client_gets_actions_of_the_right_shape(spatialvla_server, openpi_client_python):
    done = subprocess.run([str(openpi_client_python), "-c", CLIENT, str(spatialvla_server.port), API_KEY],
                          capture_output=True, text=True, timeout=300, env={**os.environ, "PYTHONPATH": ""})
    assert done.returncode == 0, done.stderr
    found = json.loads(done.stdout.strip().splitlines()[-1])
    assert found["numpy"].startswith("1.26.")
    assert found["shape"] == [4, 7] and found["second"] == [4, 7] and found["dtype"] == "float32"
    assert found["capabilities"] == ["scale"]
    assert {"infer_ms", "queue_wait_ms", "batch_size"} <= set(found["timing"])
    assert found["error"].startswith("Error in inference server:\nerror: ") and "observation/state" in found["error"]
