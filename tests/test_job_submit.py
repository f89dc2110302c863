"""`ray job submit --working-dir . -- python -m fedrsu.sweep` against a `ray start --head` cluster on loopback."""
import json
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
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slow, pytest.mark.cluster]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_http(url: str, timeout: float) -> None:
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


@pytest.fixture
def head_node():
    """A one-node cluster started with `ray start --head --block`; stopped by terminating its process group."""
    tmp = Path(tempfile.mkdtemp(prefix="rj", dir="/tmp"))  # short: Ray's socket paths have a length limit
    token = tmp / "token"
    token.write_text(secrets.token_hex(32))
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}", "RAY_AUTH_MODE": "token",
           "RAY_AUTH_TOKEN_PATH": str(token), "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ADDRESS", None)
    gcs, dash = _free_port(), _free_port()
    # Every agent port explicit and free: the defaults (dashboard agent 52365, ...) may be held by
    # the session's local Ray (the `ray_local` fixture), and a head whose agent cannot bind
    # answers every submission with "No available agent to submit job".
    agent_ports = [f"--dashboard-agent-listen-port={_free_port()}", f"--dashboard-agent-grpc-port={_free_port()}",
                   f"--runtime-env-agent-port={_free_port()}", f"--metrics-export-port={_free_port()}",
                   f"--ray-client-server-port={_free_port()}"]
    cmd = [sys.executable, "-m", "ray.scripts.scripts", "start", "--head", f"--port={gcs}", "--node-ip-address=127.0.0.1",
           *agent_ports, "--dashboard-host=127.0.0.1", f"--dashboard-port={dash}", "--include-dashboard=true", "--num-cpus=2",
           "--object-store-memory=200000000", f"--temp-dir={tmp / 'ray'}", "--disable-usage-stats", "--block"]
    log = open(tmp / "head.log", "w")
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _wait_http(f"http://127.0.0.1:{dash}/api/version", timeout=120)
        yield {"address": f"http://127.0.0.1:{dash}", "env": env, "tmp": tmp}
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        log.close()
        leftover = subprocess.run(["pgrep", "-f", str(tmp)], capture_output=True, text=True).stdout.split()
        for pid in leftover:
            os.kill(int(pid), signal.SIGKILL)
        shutil.rmtree(tmp, ignore_errors=True)
        assert not leftover, f"processes of the test cluster outlived it: {leftover}"


def _submit_when_agent_ready(cmd: list[str], env: dict[str, str], wait_s: float = 90) -> subprocess.CompletedProcess:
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


def test_smoke_sweep_runs_as_a_ray_job(head_node):
    from mlflow.tracking import MlflowClient

    tmp = head_node["tmp"]
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    runtime_env = {"env_vars": {"FEDRSU_CACHE": str(tmp / "cache")}}
    cmd = [sys.executable, "-m", "ray.scripts.scripts", "job", "submit", "--address", head_node["address"], "--working-dir",
           str(REPO), "--runtime-env-json", json.dumps(runtime_env), "--", "python", "-m", "fedrsu.sweep", "--grid",
           "sweeps/smoke.yaml", "--tracking-uri", uri, "--storage", str(tmp / "results"), "--set", "fl.rounds=1",
           "--set", "fl.algorithm=fedavg"]
    out = _submit_when_agent_ready(cmd, head_node["env"])
    assert out.returncode == 0, (out.stdout + out.stderr)[-4000:]
    assert "succeeded" in out.stdout + out.stderr
    assert "seen epe3d" in out.stdout and "mlflow ui --backend-store-uri" in out.stdout
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("fedrsu-smoke")
    runs = client.search_runs([exp.experiment_id])
    parents = [r for r in runs if r.data.tags.get("fedrsu.kind") == "sweep"]
    children = [r for r in runs if r.data.tags.get("fedrsu.kind") == "trial"]
    assert len(parents) == 1 and len(children) == 2
    assert {c.data.tags["mlflow.parentRunId"] for c in children} == {parents[0].info.run_id}
    assert sorted(c.data.tags["participation"] for c in children) == ["full", "partial"]
    assert all(c.info.status == "FINISHED" and "seen/epe3d" in c.data.metrics for c in children)
