"""A real ``mlflow server`` for tests: one worker, no job execution (it starts in seconds, not half a minute)."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from actors.startup_checks import check_tracking
from cluster_support import free_port
from fedrsu.common.configtools import ConfigError


@contextmanager
def running_mlflow_server(tmp_path: Path, wait_s: float = 120) -> Iterator[str]:
    """An ``mlflow server`` on a free port of 127.0.0.1 with its store and artifacts under ``tmp_path``, once it
    answers; its URI. It is stopped when the block ends."""
    port = free_port()
    uri = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--workers", "1", "--host", "127.0.0.1", "--port", str(port),
         "--backend-store-uri", f"sqlite:///{tmp_path / 'srv.db'}", "--artifacts-destination", str(tmp_path / "art")],
        env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"},
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                check_tracking(uri, timeout_s=2)
                break
            except ConfigError:
                if time.monotonic() > deadline or server.poll() is not None:
                    raise
                time.sleep(0.5)
        yield uri
    finally:
        server.terminate()
        server.wait(30)
