"""What a sweep checks before Ray starts and before any MLflow run exists.

A sweep that cannot write its Tune state, or cannot reach its tracking store, must fail in a
second with one line that names the place and the fix, not after Ray started and a parent run
was created (which then stays RUNNING and hides the finished sweeps in the report):

- ``--storage``: a local directory that can be created and written (a probe file);
- the tracking URI: an ``http(s)`` server answers MLflow's health endpoint within a short
  connect timeout; a SQLite store's directory is writable and an existing file is a readable
  SQLite database; a ``file:`` store's directory is writable;
- the sweep's own state directory is new: :func:`claim_sweep_dir` creates it exclusively, so
  two sweeps of one grid started in the same second never share it.
"""
from __future__ import annotations

import os
import sqlite3
import time
import urllib.error
import urllib.parse
import urllib.request
import uuid
from pathlib import Path

from fedrsu.config import ConfigError

TRACKING_TIMEOUT_S = 5.0
REMOTE_STORAGE_SCHEMES = ("s3", "gs", "gcs", "abfs", "hdfs")


def check_storage(storage: str | Path) -> Path | str:
    """``storage`` as a path that exists and is writable (created if missing), or a remote URI as is."""
    text = str(storage)
    if urllib.parse.urlparse(text).scheme in REMOTE_STORAGE_SCHEMES:
        return text
    path = Path(text).expanduser().resolve()
    if path.exists() and not path.is_dir():
        raise ConfigError("--storage", f"{path} is a file, not a directory; give a directory for the Tune state")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".fedrsu-write-check-{uuid.uuid4().hex[:8]}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError("--storage", f"cannot write the Tune state under {path}: {exc.strerror or exc}; "
                                       "give a writable directory (--storage PATH)") from exc
    return path


def _writable_dir(key: str, path: Path, what: str) -> None:
    parent = path if path.is_dir() else path.parent
    probe_from = next((p for p in (parent, *parent.parents) if p.exists()), None)
    if probe_from is None or not os.access(probe_from, os.W_OK | os.X_OK):
        raise ConfigError(key, f"cannot create {what} in {parent}: not writable; choose another --tracking-uri")


def check_sqlite_store(uri: str, path: Path) -> None:
    """An existing SQLite file must open as a database; a new one must be creatable."""
    _writable_dir("--tracking-uri", path, "the MLflow SQLite store")
    if not path.exists():
        return
    if path.is_dir():
        raise ConfigError("--tracking-uri", f"{uri}: {path} is a directory, not a SQLite file")
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=TRACKING_TIMEOUT_S) as db:
            db.execute("PRAGMA schema_version").fetchone()
            tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    except sqlite3.DatabaseError as exc:
        raise ConfigError("--tracking-uri", f"{uri}: {path} is not a readable SQLite database ({exc}); move it away "
                                            "or give another --tracking-uri") from exc
    if tables and "experiments" not in tables:
        raise ConfigError("--tracking-uri", f"{uri}: {path} is a SQLite database but not an MLflow store "
                                            f"(tables {sorted(tables)[:5]}); give another --tracking-uri")


def check_tracking_server(uri: str, timeout_s: float = TRACKING_TIMEOUT_S) -> None:
    """An MLflow server answers ``/health`` within ``timeout_s``."""
    url = uri.rstrip("/") + "/health"
    t0 = time.monotonic()
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as resp:  # noqa: S310 - the user's tracking server
            if resp.status >= 400:
                raise ConfigError("--tracking-uri", f"MLflow tracking server {uri} answered {resp.status} on /health")
    except urllib.error.HTTPError as exc:
        raise ConfigError("--tracking-uri", f"MLflow tracking server {uri} answered {exc.code} on /health; is it an "
                                            "MLflow server?") from exc
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise ConfigError("--tracking-uri", f"cannot reach the MLflow tracking server {uri} "
                                            f"({reason}; gave up after {time.monotonic() - t0:.1f} s); start it "
                                            "(mlflow server --host ... --port ...) or fix --tracking-uri") from exc


def check_tracking(uri: str, timeout_s: float = TRACKING_TIMEOUT_S) -> None:
    """Fail fast when the tracking store cannot be used (see the module docstring)."""
    parsed = urllib.parse.urlparse(uri)
    if parsed.scheme in ("http", "https"):
        check_tracking_server(uri, timeout_s)
    elif parsed.scheme == "sqlite":
        path = uri[len("sqlite:///"):] if uri.startswith("sqlite:///") else parsed.path
        check_sqlite_store(uri, Path(path if path.startswith("/") else os.path.abspath(path)))
    elif parsed.scheme in ("file", ""):
        path = Path(parsed.path or uri).expanduser()
        if path.exists() and not path.is_dir():
            raise ConfigError("--tracking-uri", f"{uri}: {path} is a file; a file store is a directory")
        _writable_dir("--tracking-uri", path, "the MLflow file store")


def claim_sweep_dir(storage: Path, base_name: str) -> str:
    """A new directory ``storage/<base_name>`` (``-2``, ``-3``... if taken), created exclusively so
    that concurrent sweeps never share (and overwrite) one resume record; returns its name."""
    for i in range(1, 1000):
        name = base_name if i == 1 else f"{base_name}-{i}"
        try:
            (storage / name).mkdir(parents=True, exist_ok=False)
            return name
        except FileExistsError:
            continue
    raise ConfigError("--storage", f"{storage}: could not claim a new sweep directory for {base_name}")
