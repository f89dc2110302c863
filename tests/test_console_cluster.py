"""A sweep on a cluster that is already up: ``ray job submit --working-dir . -- python -m fedrsu.sweep`` runs the
smoke sweep as a Ray job, and the sweep's console (``--address``, and ``ray job submit``) shows fedrsu's progress
and table only; the actors' lines that Ray forwards to the driver (``(ServerActor pid=...)``, Tune's checkpoint
lines) only with ``--verbose``; no colour codes when the output is not a terminal.

Against one real ``ray start --head`` cluster on loopback for the module (``head_node``: 2 CPUs, a 200 MB object
store, token authentication; cluster_support.py); the console checks with a one-trial, one-round tiny sweep through
``--address``, and with the smoke sweep's one job submission (a job costs its driver and its working-dir upload)."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from conftest import tiny_config_dict
from cluster_support import gcs_address, head_cluster, submit_when_agent_ready

REPO = Path(__file__).resolve().parents[1]
ESC = "\x1b["
FORWARDED = re.compile(r"\((ServerActor|ClientHost\w*|RSUClient\w*|_?[Tt]rainable\w*|fedrsu_trial\w*|\w+Actor) pid=")
pytestmark = [pytest.mark.slow, pytest.mark.cluster, pytest.mark.xdist_group("cluster")]


@pytest.fixture(scope="module")
def head_node():
    with head_cluster() as head:
        yield head


def _grid(tmp: Path) -> Path:
    base = tiny_config_dict(fl={"rounds": 1}, data={"num_points": 64}, train={"max_local_steps": 1},
                            eval={"max_pairs": 1}, runtime={"clients_per_actor": "auto", "torch_threads": 1})
    path = tmp / "quiet.yaml"
    path.write_text(yaml.safe_dump({"name": "quiet", "experiment": "fedrsu-quiet", "base": base,
                                    "grid": {"fl.algorithm": ["fedavg"]}}))
    return path


def _head_log(head: dict) -> str:
    """The head's log once ``ray start --head`` says the head is up."""
    gcs_address(head)
    return (head["tmp"] / "head.log").read_text()


def _assert_quiet(out: str, trials: int = 1) -> None:
    assert not FORWARDED.search(out), [ln for ln in out.splitlines() if FORWARDED.search(ln)][:5]
    assert "round 0: sampled" not in out and "Checkpoint successfully created" not in out
    assert ESC not in out, [ln for ln in out.splitlines() if ESC in ln][:5]
    assert "TensorBoard" not in out and "Configuration for experiment" not in out
    assert f"{trials}/{trials} trials finished" in out and re.search(r"done +\[0\] algorithm=fedavg", out)


def _sweep(head: dict, project: Path, *extra: str) -> str:
    cmd = [sys.executable, "-m", "fedrsu.sweep", "--grid", str(_grid(head["tmp"])), "--address", gcs_address(head),
           "--project-dir", str(project), "--progress-interval", "1", *extra]
    proc = subprocess.run(cmd, env=head["env"], cwd=REPO, capture_output=True, text=True, timeout=900)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    return out


def test_the_head_is_on_loopback_and_refuses_a_job_client_without_its_token(head_node):
    """`ray start --head --node-ip-address=127.0.0.1` with fedrsu's loopback environment advertises 127.0.0.1 (Ray
    alone rewrites it to the LAN address); its Jobs API answers only a client with the head's token."""
    import urllib.error
    import urllib.request

    log = re.sub(r"\x1b\[[0-9;]*m", "", _head_log(head_node))  # the node address the head resolved and prints
    assert "init(_node_ip_address='127.0.0.1')" in log, log[-2000:]
    with pytest.raises(urllib.error.HTTPError) as refused:  # no token at all
        urllib.request.urlopen(f"{head_node['address']}/api/jobs/", timeout=60)
    assert refused.value.code == 401
    wrong = {**head_node["env"], "RAY_AUTH_TOKEN": "0" * 64}  # RAY_AUTH_TOKEN wins over RAY_AUTH_TOKEN_PATH
    cmd = [sys.executable, "-m", "ray.scripts.scripts", "job", "submit", "--address", head_node["address"], "--", "true"]
    out = subprocess.run(cmd, env=wrong, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert out.returncode != 0 and "token" in (out.stdout + out.stderr).lower(), (out.stdout + out.stderr)[-2000:]


def test_a_sweep_on_a_running_cluster_shows_no_forwarded_actor_lines(head_node):
    """``--address``; the same console as a Ray job: test_smoke_sweep_runs_as_a_ray_job."""
    _assert_quiet(_sweep(head_node, head_node["tmp"] / "p1"))


def test_verbose_forwards_the_actor_lines_without_colour_codes(head_node):
    """The lines the default console hides are there: ``--verbose`` forwards the server actor's round lines."""
    loud = _sweep(head_node, head_node["tmp"] / "p2", "--verbose")
    assert "(ServerActor pid=" in loud and "round 0: sampled" in loud, loud[-4000:]
    coloured = [ln for ln in loud.splitlines() if ESC in ln]
    assert not coloured, coloured[:5]  # forwarded lines, fedrsu's and Ray's own ("Connected to Ray cluster ...")


def test_smoke_sweep_runs_as_a_ray_job(head_node):
    """The smoke sweep as a Ray job (one submission for the module: each costs a job driver and its working-dir
    upload): its runs, and the job's driver output as `ray job submit` streams it back shows no forwarded actor
    lines (as with ``--address``)."""
    from mlflow.tracking import MlflowClient

    tmp = head_node["tmp"]
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    runtime_env = {"env_vars": {"FEDRSU_CACHE": str(tmp / "cache")}}
    # Ray's own CLI colours its lines even when its stdout is no terminal (its --log-color auto): off here, so what
    # is checked is the job's output
    cmd = [sys.executable, "-m", "ray.scripts.scripts", "job", "submit", "--log-color", "false", "--address",
           head_node["address"], "--working-dir",
           str(REPO), "--runtime-env-json", json.dumps(runtime_env), "--", "python", "-m", "fedrsu.sweep", "--grid",
           "sweeps/smoke.yaml", "--tracking-uri", uri, "--storage", str(tmp / "results"), "--set", "fl.rounds=1",
           "--set", "fl.algorithm=fedavg"]
    out = submit_when_agent_ready(cmd, head_node["env"])
    assert out.returncode == 0, (out.stdout + out.stderr)[-4000:]
    assert "succeeded" in out.stdout + out.stderr
    _assert_quiet(out.stdout + out.stderr, trials=2)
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
