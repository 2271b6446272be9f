"""A policy server as a subprocess for the tests: ``python -m simpler_scale.serve … --port 0`` on 127.0.0.1, its URL read
from the line it prints once it listens; every wait bounded."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from tests.evaluation.commands import WAIT_SECONDS

API_KEY_ENV = "SIMPLER_TEST_SERVE_KEY"
API_KEY = "test-key-1234"
READY = re.compile(r"^serving .* at (ws://127\.0\.0\.1:(\d+)) ")


class Server:
    """A running ``serve`` process; ``url``, ``port``; its stderr collected (``log()``)."""

    def __init__(self, *args: str, api_key: bool = False, port: int = 0):
        env = {**os.environ}
        options = ["--host", "127.0.0.1", "--port", str(port), *args]
        if api_key:
            env[API_KEY_ENV] = API_KEY
            options += ["--api-key-env", API_KEY_ENV]
        self.process = subprocess.Popen([sys.executable, "-m", "simpler_scale.serve", *options],
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self._stderr: list[str] = []
        threading.Thread(target=lambda: self._stderr.extend(self.process.stderr), daemon=True).start()
        self.url, self.port = self._wait_ready()

    def _wait_ready(self) -> tuple[str, int]:
        found: list[re.Match] = []

        def read() -> None:
            for line in self.process.stdout:
                match = READY.match(line)
                if match:
                    found.append(match)
                    return

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        reader.join(WAIT_SECONDS)
        if not found:
            self.stop()
            raise AssertionError(f"the server did not start listening (exit code {self.process.returncode}):\n"
                                 f"{self.log()}")
        return found[0].group(1), int(found[0].group(2))

    def log(self) -> str:
        time.sleep(0.2)
        return "".join(self._stderr)

    def alive(self) -> bool:
        return self.process.poll() is None

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(WAIT_SECONDS)

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(60)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(60)


def run_command(*args: str, out: Path, env: dict | None = None) -> subprocess.Popen:
    """``python -m simpler_scale.run ARGS --out OUT --no-progress`` in the background."""
    return subprocess.Popen([sys.executable, "-m", "simpler_scale.run", *args, "--out", str(out), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **(env or {})})
