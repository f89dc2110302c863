"""Local means local: the Ray a local sweep starts (``actors.local_ray``; the ``ray_local`` fixture starts it the
same way) advertises and listens on 127.0.0.1 only, keeps Ray's token authentication on and refuses a client
without the token; the sweep refuses to start a local Ray with RAY_AUTH_MODE=disabled unless told to."""
import os
import subprocess
import sys
from pathlib import Path

import psutil

from conftest import write_grid

REPO = Path(__file__).resolve().parents[1]
LOOPBACK = {"127.0.0.1", "::ffff:127.0.0.1"}


def ray_processes() -> list[psutil.Process]:
    """This process (the driver) and every process its local Ray started (the GCS, the raylet, agents, workers)."""
    me = psutil.Process()
    return [me] + [p for p in me.children(recursive=True) if p.name() in ("gcs_server", "raylet") or
                   p.name().startswith("ray::") or any(a.name() in ("gcs_server", "raylet") for a in _parents(p))]


def _parents(p: psutil.Process) -> list[psutil.Process]:
    try:
        return p.parents()
    except psutil.Error:
        return []


def test_a_local_ray_advertises_and_listens_on_loopback_only(ray_local):
    assert {n["NodeManagerAddress"] for n in ray_local.nodes()} == {"127.0.0.1"}
    listening = []
    for p in ray_processes():
        try:
            listening += [(p.name(), c.laddr.ip, c.laddr.port) for c in p.net_connections(kind="inet")
                          if c.status == psutil.CONN_LISTEN]
        except psutil.Error:  # a worker that exited meanwhile
            continue
    names = {name for name, _, _ in listening}
    assert {"gcs_server", "raylet"} <= names, listening
    assert [s for s in listening if s[1] not in LOOPBACK] == [], listening


def test_a_local_ray_refuses_a_client_without_its_token(ray_local):
    from actors.local_ray import token_auth_on

    assert token_auth_on() and os.environ["RAY_AUTH_MODE"] == "token"  # the mode in effect, as Ray resolved it
    gcs = ray_local.get_runtime_context().gcs_address
    ask = f"from ray._raylet import GcsClient; GcsClient(address='{gcs}').internal_kv_get(b'k', b'ns', timeout=30)"
    env = {**os.environ, "RAY_AUTH_MODE": "disabled"}  # a client that sends no token
    out = subprocess.run([sys.executable, "-c", ask], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode != 0 and "InvalidAuthToken" in out.stderr, out.stderr[-2000:]
    assert ray_local.nodes()  # this driver, with the token, is answered


def test_the_sweep_refuses_a_local_ray_without_token_authentication(tmp_path, monkeypatch):
    import pytest

    from actors.local_ray import check_local_auth
    from fedrsu.config import ConfigError

    grid = write_grid(tmp_path / "g.yaml", {"seed": [0]})
    env = {**os.environ, "RAY_AUTH_MODE": "disabled", "PYTHONPATH": str(REPO)}
    env.pop("RAY_ADDRESS", None)
    out = subprocess.run([sys.executable, "-m", "fedrsu.sweep", "--grid", str(grid), "--project-dir", str(tmp_path)],
                         env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 2, out.stderr[-2000:]
    assert out.stderr.startswith("error: ") and "RAY_AUTH_MODE=disabled" in out.stderr
    assert "--allow-unauthenticated-ray" in out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.yaml"]  # refused before anything was written
    monkeypatch.setenv("RAY_AUTH_MODE", "disabled")
    with pytest.raises(ConfigError, match="--allow-unauthenticated-ray"):
        check_local_auth()
    check_local_auth(allow_unauthenticated=True)  # the explicit option lets it start


LEAN_PROBE = """
import json, psutil, socket
from actors.local_ray import init_local_ray, token_auth_on
import ray
held = socket.socket()  # Ray's fixed agent HTTP port taken, as by another Ray on the machine
try:
    held.bind(("127.0.0.1", 52365))
    held.listen()
except OSError:
    pass  # another Ray holds it already: the same condition
init_local_ray(lean=True, num_cpus=1, include_dashboard=False, object_store_memory=100 * 1024**2, log_to_driver=False)
me = psutil.Process()
procs = me.children(recursive=True)
cmds = [" ".join(p.cmdline()) for p in procs if p.is_running()]
listening = []
for p in procs:
    try:
        listening += [c.laddr.ip for c in p.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN]
    except psutil.Error:
        pass
print(json.dumps({"auth": token_auth_on(), "nodes": [n["NodeManagerAddress"] for n in ray.nodes()], "cmds": cmds,
                  "agent_http_port": ray._private.worker._global_node.dashboard_agent_listen_port,
                  "listening": listening, "ok": ray.get(ray.remote(lambda: 7).remote())}))
ray.shutdown()
"""


def test_a_lean_local_ray_keeps_token_auth_and_loopback_and_starts_no_monitors():
    """``init_local_ray(lean=True)`` (what ``actors.launch.local_server`` starts): no autoscaler monitor, no log
    monitor (``log_to_driver=False``), no API server (``include_dashboard=False``), and still 127.0.0.1 only with
    token authentication; tasks run. Its dashboard agent serves HTTP on a free port while Ray's fixed one is taken
    (Ray's default port would leave it without HTTP, after 3.4 s of retries)."""
    import json

    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_AUTH_MODE")}
    env["PYTHONPATH"] = str(REPO)
    out = subprocess.run([sys.executable, "-c", LEAN_PROBE], env=env, capture_output=True, text=True, timeout=600,
                         cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["auth"] is True and got["ok"] == 7
    assert set(got["nodes"]) == {"127.0.0.1"}
    assert any("gcs_server" in c for c in got["cmds"]) and any("raylet" in c for c in got["cmds"]), got["cmds"]
    assert not [c for c in got["cmds"] if "autoscaler/_private/monitor.py" in c or "log_monitor.py" in c], got["cmds"]
    assert not [c for c in got["cmds"] if "dashboard/dashboard.py" in c], got["cmds"]  # no API server
    assert any("DashboardAgent" in c or "dashboard/agent.py" in c for c in got["cmds"]), got["cmds"]
    assert got["agent_http_port"] > 0 and got["agent_http_port"] != 52365, got["agent_http_port"]
    assert got["listening"] and not [ip for ip in got["listening"] if ip not in LOOPBACK], got["listening"]


def test_a_local_ray_without_an_api_server_needs_the_dashboard_off():
    """``init_local_ray(api_server=False)`` refuses (before anything starts) a Ray asked to serve the dashboard."""
    import pytest
    import ray

    from actors.local_ray import init_local_ray

    before = ray.is_initialized()
    with pytest.raises(ValueError, match="include_dashboard=False"):
        init_local_ray(api_server=False, num_cpus=1)
    assert ray.is_initialized() == before  # nothing started or stopped
