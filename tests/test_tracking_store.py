"""One tracking-store check for the sweep (writes: may create a store) and the report (reads: the store must
exist), on real files: a real MLflow SQLite store, garbage bytes, a foreign SQLite database, an empty file, a
directory where a file belongs, and a port nobody listens on."""
from __future__ import annotations

import socket
import sqlite3

import pytest

from actors.startup_checks import check_tracking
from fedrsu.common.configtools import ConfigError
from fedrsu.common.tracking_store import TrackingStoreError, check_tracking_store


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _refusal(check, uri: str) -> TrackingStoreError:
    with pytest.raises(TrackingStoreError) as info:
        check(uri)
    err = info.value
    assert isinstance(err, ConfigError) and err.key == "--tracking-uri"  # exit 2 in both CLIs, names the option
    assert str(err) == f"{err.what}, --tracking-uri {uri} ({err.fix})"
    return err


def read(uri: str) -> None:
    check_tracking_store(uri)  # what the report runs


def test_both_sides_refuse_what_is_no_mlflow_store_with_the_same_reason(tmp_path):
    garbage = tmp_path / "garbage.db"
    garbage.write_bytes(bytes(range(256)) * 64)
    foreign = tmp_path / "foreign.db"
    with sqlite3.connect(foreign) as con:
        con.execute("CREATE TABLE notes (x TEXT)")
    con.close()
    (tmp_path / "dir.db").mkdir()
    cases = {f"sqlite:///{garbage}": "cannot be opened as SQLite: it is corrupt",
             f"sqlite:///{foreign}": "the SQLite file is not an MLflow store (tables: notes)",
             f"sqlite:///{tmp_path / 'dir.db'}": "is not a file",
             f"http://127.0.0.1:{_free_port()}": "cannot reach the MLflow tracking server",
             f"file://{garbage}": "is a file; a file store is a directory"}
    for uri, reason in cases.items():
        writing, reading = _refusal(check_tracking, uri), _refusal(read, uri)
        assert reason in writing.what and writing.what.split("(")[0] == reading.what.split("(")[0], uri
        if not uri.startswith("http"):  # a store that is none: the reader's fix names a store a sweep wrote
            assert "give the store a sweep wrote" in reading.fix and "give another --tracking-uri" in writing.fix
    assert garbage.read_bytes() == bytes(range(256)) * 64  # read only


def test_a_missing_store_may_be_created_by_the_sweep_but_not_read_by_the_report(tmp_path):
    new_db, new_dir, empty = tmp_path / "sub" / "new.db", tmp_path / "new-store", tmp_path / "empty.db"
    empty.write_bytes(b"")
    for uri in (f"sqlite:///{new_db}", f"file://{new_dir}", str(new_dir), f"sqlite:///{empty}"):
        check_tracking(uri)
    assert _refusal(read, f"sqlite:///{new_db}").what == "no MLflow store (the SQLite file does not exist)"
    assert _refusal(read, f"file://{new_dir}").what == "no MLflow store directory"
    assert _refusal(read, f"sqlite:///{empty}").what == "the SQLite file is not an MLflow store (tables: none)"
    assert not new_db.exists() and not new_db.parent.exists() and not new_dir.exists()  # nothing created
    blocked = tmp_path / "blocker"
    blocked.write_text("x")
    assert "cannot be created" in _refusal(check_tracking, f"sqlite:///{blocked / 'mlflow.db'}").what


def test_a_real_mlflow_store_passes_both(tmp_path):
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    MlflowClient(uri).create_experiment("x")
    check_tracking(uri)
    read(uri)
    file_store = tmp_path / "mlruns"
    file_store.mkdir()
    check_tracking(file_store.as_uri())
    read(file_store.as_uri())
