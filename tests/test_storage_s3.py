"""``--storage s3://...``: a sweep, its Tune state and its own state file on a real S3-compatible
server (moto's server mode on 127.0.0.1), then ``--resume`` from there."""
import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from conftest import tiny_config_dict

moto_server = pytest.importorskip("moto.server")
boto3 = pytest.importorskip("boto3")

REPO = Path(__file__).resolve().parents[1]
BUCKET = "fedrsu-test"


@pytest.fixture(scope="module")
def s3():
    """A moto S3 server on a free port of 127.0.0.1 with one bucket; the AWS environment that points at it."""
    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # moto's request log
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_ENDPOINT_URL_S3": f"http://{host}:{port}", "AWS_EC2_METADATA_DISABLED": "true"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    client = boto3.client("s3", endpoint_url=env["AWS_ENDPOINT_URL_S3"])
    client.create_bucket(Bucket=BUCKET)
    try:
        yield env, client
    finally:
        for k, v in saved.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
        server.stop()


def keys(client, prefix: str) -> list[str]:
    pages = client.get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=prefix)
    return [o["Key"] for page in pages for o in page.get("Contents", [])]


def test_check_storage_probes_a_bucket_by_writing_and_deleting(s3):
    from actors.startup_checks import check_storage
    from fedrsu.config import ConfigError

    _, client = s3
    assert check_storage(f"s3://{BUCKET}/probe") == f"s3://{BUCKET}/probe"
    assert not any(".fedrsu-write-check" in k for k in keys(client, "probe"))  # the probe object is gone
    with pytest.raises(ConfigError, match=r"--storage.*s3://no-such-bucket/x.*(not found|NoSuchBucket)"):
        check_storage("s3://no-such-bucket/x")


def test_state_file_round_trip_and_find_sweep_on_s3(s3):
    from actors.startup_checks import claim_sweep_dir, open_storage
    from actors.sweep_driver import STATE_FILE, SweepState, find_sweep

    store = open_storage(f"s3://{BUCKET}/state")
    name = claim_sweep_dir(store, "g-1")
    assert claim_sweep_dir(store, "g-1") == "g-1-2"  # taken once it exists
    state = SweepState("grid.yaml", "g", None, [], "fp", ["t0"], "sqlite:///x.db", "1", "run", [2.0])
    state.save(store.child(name))
    assert f"state/{name}/{STATE_FILE}" in keys(s3[1], "state/")
    found = find_sweep(f"s3://{BUCKET}/state", "g")
    assert found.uri == f"s3://{BUCKET}/state/{name}"
    assert SweepState.load(found).parent_run_id == "run"


def run_cli(args: list[str], env: dict, cwd: Path) -> subprocess.CompletedProcess:
    full = {**os.environ, **env, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "fedrsu.sweep", *args], env=full, cwd=cwd, capture_output=True,
                          text=True, timeout=600)


@pytest.mark.slow
def test_sweep_and_resume_with_storage_on_s3(s3, tmp_path):
    """The cheapest real sweep (one trial, one round) with its Tune experiment on S3; then a
    ``--resume`` of the finished sweep from there reports every trial done and reuses the parent run."""
    from mlflow.tracking import MlflowClient

    env, client = s3
    # one client actor hosts every client (a trial starts 2 actors): what is tested is the storage, not the actors
    base = tiny_config_dict(fl={"rounds": 1}, runtime={"clients_per_actor": 8, "torch_threads": 1})
    grid = tmp_path / "g.yaml"
    grid.write_text(yaml.safe_dump({"name": "s3", "experiment": "fedrsu-test", "base": base,
                                    "grid": {"fl.algorithm": ["fedavg"]}}))
    common = ["--grid", str(grid), "--project-dir", str(tmp_path), "--num-cpus", "2", "--storage", f"s3://{BUCKET}/x"]
    first = run_cli(common, env, tmp_path)
    out = first.stdout + first.stderr
    assert first.returncode == 0, out[-4000:]
    assert "1/1 trials finished" in out and f"Tune state s3://{BUCKET}/x/s3-" in out
    objects = keys(client, "x/")
    (state_key,) = [k for k in objects if k.endswith("/fedrsu_sweep.json")]
    exp = state_key.rsplit("/", 1)[0]
    assert any(k.startswith(exp + "/") and "experiment_state" in k for k in objects)  # Tune's own state
    assert any("/checkpoint_000000/" in k for k in objects)  # the trial's checkpoint went to S3 too
    assert not (tmp_path / "ray_results").exists()
    state = json.loads(client.get_object(Bucket=BUCKET, Key=state_key)["Body"].read())
    parent = MlflowClient(state["tracking_uri"]).get_run(state["parent_run_id"])
    assert parent.data.tags["tune_path"] == f"s3://{exp.replace('x/', f'{BUCKET}/x/', 1)}"

    # the latest sweep of the grid under --storage is what --resume finds (find_sweep on S3 is tested above); the
    # sweep named by its URI resumes from there
    from actors.sweep_driver import find_sweep

    assert find_sweep(f"s3://{BUCKET}/x", "s3").uri == f"s3://{BUCKET}/{exp}"
    by_uri = run_cli(["--grid", str(grid), "--project-dir", str(tmp_path), "--num-cpus", "2",
                      "--resume", f"s3://{BUCKET}/{exp}"], env, tmp_path)
    out = by_uri.stdout + by_uri.stderr
    assert by_uri.returncode == 0 and "1/1 trials finished" in by_uri.stdout, out[-4000:]
    assert state["parent_run_id"] in out
    runs = MlflowClient(state["tracking_uri"]).search_runs([state["experiment_id"]])
    assert len(runs) == 2  # one parent, one child: the resumes created no run
