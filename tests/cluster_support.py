"""A real one-node Ray cluster for the tests that need one started apart from the session's local Ray
(``ray start --head`` on loopback, as a user runs it), and ``ray job submit`` against it."""
from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from contextlib import contextmanager
from pathlib import Path

from actors.local_ray import loopback_env

REPO = Path(__file__).resolve().parents[1]
STOP_GRACE_S = 5.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url: str, timeout: float) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            urllib.request.urlopen(url, timeout=2)
            return
        except urllib.error.HTTPError:  # answering (401 without the token): up
            return
        except (urllib.error.URLError, OSError):  # not up yet
            time.sleep(1)
    raise TimeoutError(f"{url} did not answer within {timeout} s")


@contextmanager
def head_cluster():
    """A one-node cluster started with `ray start --head --block` on loopback (2 CPUs, a 200 MB object store, token
    authentication); stopped by terminating its process group (killed when it has not stopped within
    ``STOP_GRACE_S``: a clean stop takes Ray about 30 s and tells the tests nothing)."""
    tmp = Path(tempfile.mkdtemp(prefix="rj", dir="/tmp"))  # short: Ray's socket paths have a length limit
    token = tmp / "token"
    token.write_text(secrets.token_hex(32))
    # --node-ip-address=127.0.0.1 alone is rewritten to the LAN address by Ray: loopback_env keeps it (actors.local_ray)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}", "RAY_AUTH_MODE": "token",
           "RAY_AUTH_TOKEN_PATH": str(token), "RAY_USAGE_STATS_ENABLED": "0", **loopback_env()}
    env.pop("RAY_ADDRESS", None)
    gcs, dash = free_port(), free_port()
    # Every agent port explicit and free: the defaults (dashboard agent 52365, ...) may be held by
    # the session's local Ray (the `ray_local` fixture), and a head whose agent cannot bind
    # answers every submission with "No available agent to submit job".
    agent_ports = [f"--dashboard-agent-listen-port={free_port()}", f"--dashboard-agent-grpc-port={free_port()}",
                   f"--runtime-env-agent-port={free_port()}", f"--metrics-export-port={free_port()}",
                   f"--ray-client-server-port={free_port()}"]
    cmd = [sys.executable, "-m", "ray.scripts.scripts", "start", "--head", f"--port={gcs}", "--node-ip-address=127.0.0.1",
           *agent_ports, "--dashboard-host=127.0.0.1", f"--dashboard-port={dash}", "--include-dashboard=true", "--num-cpus=2",
           "--object-store-memory=200000000", f"--temp-dir={tmp / 'ray'}", "--disable-usage-stats", "--block"]
    log = open(tmp / "head.log", "w")
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        wait_http(f"http://127.0.0.1:{dash}/api/version", timeout=120)
        yield {"address": f"http://127.0.0.1:{dash}", "gcs": f"127.0.0.1:{gcs}", "env": env, "tmp": tmp}
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=60)
        log.close()
        for pid in _processes_of(tmp):  # a process Ray started in a group of its own
            os.kill(pid, signal.SIGKILL)
        time.sleep(0.5)
        leftover = _processes_of(tmp)
        shutil.rmtree(tmp, ignore_errors=True)
        assert not leftover, f"processes of the test cluster outlived it: {leftover}"


def gcs_address(head: dict, wait_s: float = 120) -> str:
    """The GCS address of a :func:`head_cluster` once ``ray start --head`` says the head is up (the dashboard may
    answer a little earlier): the port the head was given (on loopback, ``ray start`` prints no ``--address`` line)."""
    deadline = time.monotonic() + wait_s
    while True:
        log = (head["tmp"] / "head.log").read_text()
        if "Ray runtime started" in log:
            return head["gcs"]
        assert time.monotonic() < deadline, f"the head did not say it started after {wait_s} s:\n{log[-2000:]}"
        time.sleep(1)


def _processes_of(tmp: Path) -> list[int]:
    """The processes whose command line names the cluster's directory."""
    return [int(p) for p in subprocess.run(["pgrep", "-f", str(tmp)], capture_output=True, text=True).stdout.split()]


def submit_when_agent_ready(cmd: list[str], env: dict[str, str], wait_s: float = 90) -> subprocess.CompletedProcess:
    """`ray job submit`, retried while the head's job agent has not registered yet.

    Ray's dashboard answers 500 "No available agent to submit job, please try again later"
    until the node's dashboard agent is up; that can take a minute on a loaded 2-core box.
    """
    deadline = time.time() + wait_s
    while True:
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900, cwd=REPO)
        if out.returncode == 0 or "No available agent" not in out.stderr + out.stdout or time.time() > deadline:
            return out
        time.sleep(3)
