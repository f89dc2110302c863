"""Issue 31 part 2: the tracking store under concurrent sweeps and corruption.

Two sweeps started at once on a new SQLite file both work (MLflow's tables are created once, under
``fcntl.flock`` on ``<file>.lock``); a corrupt SQLite store is refused by the start-up check, before
Ray starts, and left byte for byte as it was; a real ``mlflow server`` serves two concurrent sweeps.
"""
from __future__ import annotations

import hashlib
import os
import random
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from mlflow.entities import Param
from mlflow.tracking import MlflowClient

from cluster_support import gcs_address, head_cluster
from conftest import write_grid
from mlflow_server_support import running_mlflow_server
from fedrsu.common.configtools import ConfigError
from fedrsu.common.tracking_store import check_tracking_store
from fedrsu.sweep import main

REPO = Path(__file__).resolve().parents[1]
SMOKE = str(REPO / "sweeps" / "smoke.yaml")


def _together(argvs: list[list[str]], cwd: Path, timeout: float, env: dict | None = None) -> list[tuple[int, str]]:
    """Start one subprocess per ``argvs`` entry (python arguments) at once; (exit status, output) of each."""
    env = {**(env or os.environ), "PYTHONPATH": str(REPO)}
    procs = [subprocess.Popen([sys.executable, *argv], cwd=cwd, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for argv in argvs]
    try:
        outs = [p.communicate(timeout=timeout)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return [(p.returncode, out) for p, out in zip(procs, outs)]


def test_two_processes_creating_a_new_sqlite_store_at_once_both_succeed(tmp_path):
    """The store's first use, where MLflow creates its tables, by two processes released at the same
    instant after their imports (without the lock one of them usually fails: 'table ... already
    exists', 'duplicate column name', an alembic revision error)."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    code = ("import sys, time\nfrom pathlib import Path\nfrom actors.tracking import prepare_experiment\n"
            "Path(f'ready{sys.argv[1]}').touch()\n"
            "while not (Path('ready0').exists() and Path('ready1').exists()): time.sleep(0.001)\n"
            f"print('id', prepare_experiment({uri!r}, 'same'))")
    results = _together([["-c", code, "0"], ["-c", code, "1"]], tmp_path, timeout=300)
    assert [rc for rc, _ in results] == [0, 0], "\n".join(out[-2000:] for _, out in results)
    ids = {line for _, out in results for line in out.splitlines() if line.startswith("id ")}
    assert len(ids) == 1  # one experiment, created by one and found by the other
    assert sorted(e.name for e in MlflowClient(uri).search_experiments()) == ["Default", "same"]


def _real_store(db: Path) -> None:
    """An MLflow store with an experiment of 20 runs (params, a metric): a few hundred pages."""
    client = MlflowClient(f"sqlite:///{db}")
    exp = client.create_experiment("x")
    for i in range(20):
        run = client.create_run(exp).info.run_id
        client.log_batch(run, params=[Param(f"p{k}", "v" * 50) for k in range(20)])
        client.log_metric(run, "m", i)


def test_a_store_with_overwritten_pages_is_refused_before_ray_and_left_untouched(tmp_path, capsys):
    """Three pages of a real store overwritten: its table list still reads (the old check passed it);
    SQLite's quick_check refuses it, the sweep exits 2 with one error line, the file is unchanged."""
    db = tmp_path / "mlflow.db"
    _real_store(db)
    with sqlite3.connect(db) as con:
        page = con.execute("PRAGMA page_size").fetchone()[0]
    data = bytearray(db.read_bytes())
    pages, rng = len(data) // page, random.Random(31)
    for k in (pages // 3, pages // 2, 2 * pages // 3):
        data[k * page:(k + 1) * page] = rng.randbytes(page)
    db.write_bytes(bytes(data))
    digest = hashlib.sha256(db.read_bytes()).hexdigest()
    con = sqlite3.connect(f"{db.as_uri()}?mode=ro", uri=True)
    assert {"runs", "experiments"} <= {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    con.close()
    capsys.readouterr()  # MLflow's lines from creating the store
    rc = main(["--grid", SMOKE, "--tracking-uri", f"sqlite:///{db}", "--storage", str(tmp_path / "rr")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: the MLflow SQLite store is corrupt: SQLite's "
                                                           "quick_check reports 'Page "), err
    assert f"--tracking-uri sqlite:///{db}" in err[0] and "the file was left as it is" in err[0]
    assert hashlib.sha256(db.read_bytes()).hexdigest() == digest
    with pytest.raises(ConfigError, match="quick_check"):  # the report's side refuses it too
        check_tracking_store(f"sqlite:///{db}")
    assert hashlib.sha256(db.read_bytes()).hexdigest() == digest


@pytest.fixture(scope="module")
def ray_head():
    """One Ray head both sweeps of a test join (two local Rays starting at the same instant on a small,
    busy machine time out in Ray's own node start-up, which is not what these tests are about)."""
    with head_cluster() as head:
        yield {**head, "gcs": gcs_address(head)}


def _sweep_argv(grid: Path, project: Path, head: dict, *extra: str) -> list[str]:
    return ["-m", "fedrsu.sweep", "--grid", str(grid), "--project-dir", str(project), "--address", head["gcs"], *extra]


def _assert_two_sweeps_tracked(uri: str, results: list[tuple[int, str]]) -> None:
    """Both sweeps exit 0; the store holds both parents, each with its finished child."""
    assert [rc for rc, _ in results] == [0, 0], "\n=====\n".join(out[-3000:] for _, out in results)
    client = MlflowClient(uri)
    (exp,) = [e for e in client.search_experiments() if e.name == "fedrsu-test"]
    runs = client.search_runs([exp.experiment_id])
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    assert len(parents) == 2 and all(p.info.status == "FINISHED" for p in parents)
    for p in parents:
        kids = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == p.info.run_id]
        assert len(kids) == 1 and kids[0].info.status == "FINISHED", [k.info.status for k in kids]


def _tiny_grid(tmp_path: Path) -> Path:
    """One trial of one round whose one client actor hosts every client (what is tested is the tracking store)."""
    return write_grid(tmp_path / "g.yaml", {"fl.algorithm": ["fedavg"]}, name="pair", fl={"rounds": 1},
                      runtime={"clients_per_actor": 8, "torch_threads": 1})


@pytest.mark.slow
def test_two_sweeps_started_together_on_a_new_sqlite_store_both_work(tmp_path, ray_head):
    grid = _tiny_grid(tmp_path)
    argv = _sweep_argv(grid, tmp_path, ray_head)
    results = _together([argv, argv], tmp_path, timeout=900, env=ray_head["env"])
    _assert_two_sweeps_tracked(f"sqlite:///{tmp_path / 'mlflow.db'}", results)


@pytest.fixture
def mlflow_server(tmp_path):
    """A real ``mlflow server`` (one worker, no job execution) on a free port; its URI."""
    with running_mlflow_server(tmp_path) as uri:
        yield uri


@pytest.mark.slow
def test_two_sweeps_on_one_mlflow_server_both_work(tmp_path, ray_head, mlflow_server):
    grid = _tiny_grid(tmp_path)
    argv = _sweep_argv(grid, tmp_path, ray_head, "--tracking-uri", mlflow_server)
    results = _together([argv, argv], tmp_path, timeout=900, env=ray_head["env"])
    _assert_two_sweeps_tracked(mlflow_server, results)
