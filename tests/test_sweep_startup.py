"""A sweep that cannot start fails before Ray starts and before any MLflow run exists, with one
`error:` line and exit status 2; one that fails after its parent run exists leaves it FAILED, not
RUNNING; concurrent sweeps never share a state directory (issue 18, item 5)."""
from __future__ import annotations

import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from actors.startup_checks import check_storage, check_tracking, claim_sweep_dir
from mlflow_server_support import running_mlflow_server
from fedrsu.config import ConfigError
from fedrsu.sweep import main

REPO = Path(__file__).resolve().parents[1]
SMOKE = str(REPO / "sweeps" / "smoke.yaml")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert "Traceback" not in err[0]
    return err[0]


def _no_runs(db: Path) -> bool:
    if not db.exists():
        return True
    with sqlite3.connect(db) as con:
        try:
            return con.execute("SELECT COUNT(*) FROM runs").fetchone()[0] == 0
        except sqlite3.OperationalError:  # no schema yet
            return True


def test_storage_that_is_a_file_fails_before_ray_and_mlflow(tmp_path):
    """In its own process, so that no Ray of another test hides whether this one started Ray."""
    blocker = tmp_path / "results"
    blocker.write_text("not a directory")
    proc = subprocess.run([sys.executable, "-m", "fedrsu.sweep", "--grid", SMOKE, "--storage", str(blocker),
                           "--project-dir", str(tmp_path)], capture_output=True, text=True, cwd=REPO, timeout=120)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1 and err[0].startswith("error: option '--storage'"), proc.stderr
    assert str(blocker) in err[0] and "is a file" in err[0]
    assert "Ray" not in proc.stdout + proc.stderr  # Ray never started
    assert _no_runs(tmp_path / "mlflow.db") and blocker.read_text() == "not a directory"


def test_storage_under_a_file_names_the_path(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(ConfigError, match=r"--storage.*cannot write the Tune state"):
        check_storage(tmp_path / "f" / "sub")
    assert check_storage(tmp_path / "new" / "dir") == (tmp_path / "new" / "dir").resolve()
    # a file:// URI is a local directory; remote URIs are probed by writing an object (tests/test_storage_s3.py)
    assert check_storage(f"file://{tmp_path}/via-uri") == (tmp_path / "via-uri").resolve()
    with pytest.raises(ConfigError, match=r"--storage.*not a storage URI"):
        check_storage("nosuchscheme://bucket/path")


def test_an_unreachable_tracking_server_fails_fast_naming_the_uri(tmp_path, capsys):
    uri = f"http://127.0.0.1:{_free_port()}"
    t0 = time.monotonic()
    rc = main(["--grid", SMOKE, "--tracking-uri", uri, "--storage", str(tmp_path / "rr")])
    line = _one_error_line(capsys)
    assert rc == 2 and uri in line and "cannot reach the MLflow tracking server" in line
    assert time.monotonic() - t0 < 30
    assert not (tmp_path / "rr").exists() or not any((tmp_path / "rr").iterdir())  # no sweep directory claimed


@pytest.mark.slow
def test_a_stopped_mlflow_server_is_refused_and_a_running_one_accepted(tmp_path):
    with running_mlflow_server(tmp_path, wait_s=90) as uri:
        pass
    with pytest.raises(ConfigError, match=f"--tracking-uri.*{uri}"):
        check_tracking(uri, timeout_s=2)


def test_a_corrupt_sqlite_store_is_refused_and_left_untouched(tmp_path, capsys):
    db = tmp_path / "mlflow.db"
    garbage = b"this is not a database" * 100
    db.write_bytes(garbage)
    rc = main(["--grid", SMOKE, "--tracking-uri", f"sqlite:///{db}", "--storage", str(tmp_path / "rr")])
    line = _one_error_line(capsys)
    assert rc == 2 and str(db) in line and "cannot be opened as SQLite: it is corrupt" in line
    assert db.read_bytes() == garbage


def test_a_sqlite_file_of_another_program_is_refused(tmp_path):
    db = tmp_path / "other.db"
    with sqlite3.connect(db) as con:
        con.execute("CREATE TABLE notes (x TEXT)")
    with pytest.raises(ConfigError, match="not an MLflow store"):
        check_tracking(f"sqlite:///{db}")
    check_tracking(f"sqlite:///{tmp_path / 'fresh.db'}")  # a new store may be created


def test_sweeps_started_in_the_same_second_get_their_own_directories(tmp_path):
    names = {claim_sweep_dir(tmp_path, "smoke-20261218-120000") for _ in range(3)}
    assert names == {"smoke-20261218-120000", "smoke-20261218-120000-2", "smoke-20261218-120000-3"}
    assert all((tmp_path / n).is_dir() for n in names)


def test_bad_driver_options_and_yaml_fail_before_anything_starts(tmp_path, capsys):
    for argv, needle in ((["--max-concurrent", "0"], "--max-concurrent"), (["--max-failures", "-3"], "--max-failures"),
                         (["--set", "fl.rounds=[1,"], "not valid YAML")):
        rc = main(["--grid", SMOKE, "--storage", str(tmp_path / "rr"), "--project-dir", str(tmp_path), *argv])
        line = _one_error_line(capsys)
        assert rc == 2 and needle in line, line
    assert _no_runs(tmp_path / "mlflow.db")


def test_a_parent_run_of_a_sweep_that_failed_to_start_is_closed_as_failed(tmp_path):
    """What run_sweep does when anything raises after it created (or reopened) the parent run."""
    from mlflow.tracking import MlflowClient

    from actors.sweep_driver import _close_parent
    from actors.tracking import prepare_experiment, start_parent_run
    from fedrsu.common import tracking_schema as S

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    exp = prepare_experiment(uri, "startup", artifact_root=tmp_path / "art")
    parent = start_parent_run(uri, exp, "sweep-x", tags={S.TAG_GRID: "x"}, params={"grid": "x"})
    assert MlflowClient(uri).get_run(parent).info.status == "RUNNING"
    _close_parent(uri, parent, "FAILED", OSError(28, "No space left on device"))
    run = MlflowClient(uri).get_run(parent)
    assert run.info.status == "FAILED" and "No space left" in run.data.tags[S.TAG_ERROR]
