"""Is a tracking URI an MLflow store this command can use? Checked before MLflow opens it.

One check for both sides (standard library only, so MLflow never creates or migrates tables in
something that is no store, and neither side needs MLflow to say so):

- the sweep writes (``create=True``, ``actors.startup_checks.check_tracking``): a missing SQLite file
  or file-store directory may be created where its directory is writable;
- the report reads (``create=False``, ``dashboards.runs.check_tracking_store``): the store must exist.

Either way an ``http(s)`` server must answer MLflow's ``/health`` within a short timeout, an existing
SQLite file must open read-only as a database holding MLflow's tables and pass SQLite's
``PRAGMA quick_check`` (a corrupt store is refused and left byte for byte as it was), and a ``file:``
store must be a directory. A refusal is one :class:`TrackingStoreError` line: what,
``--tracking-uri <uri>``, the fix.

Sweeps that share one SQLite file serialise on :func:`store_lock` (``fcntl.flock`` on ``<file>.lock``
beside it): a sweep creates MLflow's tables under the exclusive lock
(``actors.tracking.ensure_store``), the start-up check reads under the shared one, so two sweeps
started at once on a new file neither both create the tables nor check a half-created store.
"""
from __future__ import annotations

import fcntl
import os
import sqlite3
import time
from contextlib import contextmanager
import urllib.error
import urllib.request
from pathlib import Path
from typing import Iterator
from urllib.parse import unquote, urlparse

from fedrsu.common.configtools import ConfigError

OPTION = "--tracking-uri"
TIMEOUT_S = 5.0
MLFLOW_TABLES = frozenset({"experiments", "runs", "tags", "metrics", "params"})  # a SQLite file without them is no store
READ_FIX = f"give the store a sweep wrote, e.g. {OPTION} sqlite:///$PWD/mlflow.db"
WRITE_FIX = f"move it away or give another {OPTION}"
SERVER_FIX = f"start it (mlflow server --host ... --port ...) or fix {OPTION}"
LOCK_WAIT_S = 300.0  # how long a sweep waits for another one creating the same SQLite store
CORRUPT_FIX = (f"restore it from a backup, or save what it holds (sqlite3 FILE .recover > dump.sql), or give another "
               f"{OPTION}")


class TrackingStoreError(ConfigError):
    """A tracking URI that cannot be used: ``what``, ``where`` (``--tracking-uri <uri>``) and the ``fix``, in
    the one-line form of :class:`fedrsu.common.cli_errors.UsageError`; a ``ConfigError`` of the option ``--tracking-uri``."""

    def __init__(self, what: str, uri: str, fix: str):
        self.key = OPTION
        self.what, self.where, self.fix = what, f"{OPTION} {uri}", fix
        ValueError.__init__(self, f"{what}, {self.where} ({fix})")


def sqlite_path(uri: str) -> Path | None:
    """The file of a ``sqlite:///<path>`` (or ``sqlite+<driver>:///``) URI, absolute; None for other URIs
    (and for an in-memory store)."""
    scheme, sep, rest = uri.partition(":///")
    if not sep or scheme.split("+")[0] != "sqlite":
        return None
    rest = rest.split("?")[0]
    return Path(os.path.abspath(rest)) if rest and rest != ":memory:" else None


def lock_path(db: Path) -> Path:
    """The lock file of SQLite store ``db``: ``<db>.lock`` beside it."""
    return db.with_name(db.name + ".lock")


@contextmanager
def store_lock(db: Path, uri: str, *, exclusive: bool, wait_s: float = LOCK_WAIT_S) -> Iterator[None]:
    """Hold ``fcntl.flock`` on :func:`lock_path` (exclusive or shared) for the block; waits up to
    ``wait_s`` for another holder. Where the lock file cannot be created (a read-only directory)
    the block runs unlocked: nothing could create the store there anyway."""
    lock = lock_path(db)
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        fd = None
    try:
        deadline = time.monotonic() + wait_s
        while fd is not None:
            try:
                fcntl.flock(fd, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise TrackingStoreError(f"another process has held the store's lock {lock} for over {wait_s:.0f} s",
                                             uri, f"wait for the sweep creating the store, or give another {OPTION}")
                time.sleep(0.1)
        yield
    finally:
        if fd is not None:
            os.close(fd)  # releases the lock


def _sqlite_tables(uri: str, db: Path, timeout_s: float, fix: str) -> set[str]:
    """The tables of SQLite file ``db``, opened read-only, once ``PRAGMA quick_check`` passed."""
    try:
        con = sqlite3.connect(f"{db.as_uri()}?mode=ro", uri=True, timeout=timeout_s)
        try:
            tables = {row[0] for row in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            problems = [line for row in con.execute("PRAGMA quick_check(3)") for line in str(row[0]).splitlines()
                        if line and not line.startswith("***")]  # "*** in database main ***" heads the list
        finally:
            con.close()
    except sqlite3.DatabaseError as exc:
        raise TrackingStoreError(f"the MLflow store cannot be opened as SQLite: it is corrupt or no SQLite file ({exc})",
                                 uri, fix) from exc
    if problems != ["ok"]:
        raise TrackingStoreError("the MLflow SQLite store is corrupt: SQLite's quick_check reports "
                                 f"'{'; '.join(problems)}'; the file was left as it is", uri, CORRUPT_FIX)
    return tables


def _creatable(uri: str, path: Path, what: str) -> None:
    """``path`` can be created: its nearest existing ancestor is a writable directory."""
    parent = path.parent
    probe_from = next((p for p in (parent, *parent.parents) if p.exists()), None)
    if probe_from is None or not probe_from.is_dir() or not os.access(probe_from, os.W_OK | os.X_OK):
        raise TrackingStoreError(f"{what} cannot be created in {parent}: not writable", uri, f"give another {OPTION}")


def check_server(uri: str, timeout_s: float = TIMEOUT_S) -> None:
    """An MLflow server answers ``/health`` within ``timeout_s``."""
    t0 = time.monotonic()
    try:
        with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=timeout_s) as resp:  # noqa: S310 - the user's server
            status = resp.status
    except urllib.error.HTTPError as exc:
        status = exc.code
    except (urllib.error.URLError, OSError) as exc:
        raise TrackingStoreError(f"cannot reach the MLflow tracking server ({getattr(exc, 'reason', exc)}; gave up "
                                 f"after {time.monotonic() - t0:.1f} s)", uri, SERVER_FIX) from exc
    if status >= 400:
        raise TrackingStoreError(f"the tracking server answered {status} on /health: is it an MLflow server?", uri,
                                 SERVER_FIX)


def check_tracking_store(uri: str, *, create: bool = False, timeout_s: float = TIMEOUT_S) -> None:
    """Refuse a tracking URI that is no usable MLflow store (see the module docstring); reads only.
    ``create``: a store that does not exist yet may be created (the sweep), else it must exist (the report)."""
    fix = WRITE_FIX if create else READ_FIX
    db = sqlite_path(uri)
    if db is not None:
        if not db.exists():
            if not create:
                raise TrackingStoreError("no MLflow store (the SQLite file does not exist)", uri, READ_FIX)
            _creatable(uri, db, "the MLflow SQLite store")
            return
        if not db.is_file():
            raise TrackingStoreError(f"the SQLite store path {db} is not a file", uri, fix)
        if create:  # a sweep that may be creating this store right now holds the exclusive lock
            with store_lock(db, uri, exclusive=False):
                tables = _sqlite_tables(uri, db, timeout_s, fix)
        else:
            tables = _sqlite_tables(uri, db, timeout_s, fix)
        if (tables or not create) and not MLFLOW_TABLES <= tables:  # an empty SQLite file becomes a store
            raise TrackingStoreError(f"the SQLite file is not an MLflow store (tables: {', '.join(sorted(tables)) or 'none'})",
                                     uri, fix)
        return
    parsed = urlparse(uri)
    if parsed.scheme in ("http", "https"):
        check_server(uri, timeout_s)
    elif parsed.scheme in ("", "file"):
        root = Path(unquote(parsed.path) if parsed.scheme else uri).expanduser()
        if root.is_dir():
            return
        if root.exists():
            raise TrackingStoreError(f"{root} is a file; a file store is a directory", uri, fix)
        if not create:
            raise TrackingStoreError("no MLflow store directory", uri, READ_FIX)
        _creatable(uri, root, "the MLflow file store")
