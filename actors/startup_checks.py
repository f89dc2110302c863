"""What a sweep checks before Ray starts and before any MLflow run exists.

A sweep that cannot write its Tune state, or cannot reach its tracking store, must fail in a
second with one line that names the place and the fix, not after Ray started and a parent run
was created (which then stays RUNNING and hides the finished sweeps in the report):

- ``--storage``: a local directory that can be created and written (a probe file), or a URI
  that pyarrow's filesystems take (``s3://``, ``gs://``, ``file://``...) under which a probe
  object can be written and deleted (:class:`Storage` is how the sweep reads and writes there);
- the tracking URI (:mod:`fedrsu.common.tracking_store`, shared with the report): an ``http(s)`` server
  answers MLflow's health endpoint within a short timeout; an existing SQLite file is a readable
  MLflow store, a new one can be created; a ``file:`` store is a directory or can be created;
- the sweep's own state directory is new: :func:`claim_sweep_dir` creates it exclusively, so
  two sweeps of one grid started in the same second never share it.
"""
from __future__ import annotations

import urllib.parse
import uuid
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.fs as pafs

from fedrsu.config import ConfigError
from fedrsu.common.tracking_store import TIMEOUT_S as TRACKING_TIMEOUT_S, check_tracking_store

REMOTE_STORAGE_SCHEMES = ("s3", "gs", "gcs", "abfs", "abfss", "hdfs", "viewfs")


def is_uri(text: str) -> bool:
    """A ``scheme://`` URI (a Windows drive letter is no scheme)."""
    scheme = urllib.parse.urlparse(str(text)).scheme
    return "://" in str(text) and len(scheme) > 1


@dataclass(frozen=True)
class Storage:
    """Where a sweep keeps its Tune experiments and state files: a local directory (``fs`` is
    None, ``path`` absolute) or a pyarrow filesystem and a path on it (``uri`` is what the user
    sees and gives to ``--resume``, without credentials or query options)."""

    path: str
    uri: str
    fs: pafs.FileSystem | None = None

    @property
    def remote(self) -> bool:
        return self.fs is not None

    def child(self, name: str) -> "Storage":
        if self.fs is None:
            p = str(Path(self.path) / name)
            return Storage(p, p)
        return Storage(f"{self.path.rstrip('/')}/{name}", f"{self.uri.rstrip('/')}/{name}", self.fs)

    @property
    def name(self) -> str:
        return self.path.rstrip("/").rsplit("/", 1)[-1]

    @property
    def parent(self) -> "Storage":
        if self.fs is None:
            p = str(Path(self.path).parent)
            return Storage(p, p)
        return Storage(self.path.rstrip("/").rsplit("/", 1)[0], self.uri.rstrip("/").rsplit("/", 1)[0], self.fs)

    def _fs(self) -> pafs.FileSystem:
        return self.fs or pafs.LocalFileSystem()

    def exists(self) -> bool:
        return self._fs().get_file_info(self.path).type != pafs.FileType.NotFound

    def write_text(self, text: str) -> None:
        if self.fs is None:
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            Path(self.path).write_text(text)
            return
        with self.fs.open_output_stream(self.path) as out:
            out.write(text.encode())

    def read_text(self) -> str:
        if self.fs is None:
            return Path(self.path).read_text()
        with self.fs.open_input_stream(self.path) as f:
            return f.read().decode()

    def subdirs(self) -> list["Storage"]:
        """The directories right under this one (none if it does not exist)."""
        try:
            infos = self._fs().get_file_info(pafs.FileSelector(self.path, allow_not_found=True, recursive=False))
        except (OSError, pa.ArrowException):
            return []
        return [self.child(i.base_name) for i in infos if i.type == pafs.FileType.Directory]

    def __str__(self) -> str:
        return self.uri


def open_storage(storage: "str | Path | Storage") -> Storage:
    """``storage`` (a local path, ``file://`` URI, or a URI of a pyarrow filesystem: ``s3://bucket/prefix``,
    ``gs://...``) as a :class:`Storage`; S3 credentials and endpoint come from the usual AWS
    environment (``AWS_ACCESS_KEY_ID``, ``AWS_ENDPOINT_URL_S3``...) or the URI's query options."""
    if isinstance(storage, Storage):
        return storage
    text = str(storage)
    if not is_uri(text):
        p = str(Path(text).expanduser().resolve())
        return Storage(p, p)
    try:
        fs, path = pafs.FileSystem.from_uri(text)
    except (ValueError, OSError, TypeError) as exc:  # ArrowInvalid is a ValueError
        raise ConfigError("--storage", f"{text} is not a storage URI that pyarrow's filesystems take ({exc}); "
                                       "give a local path, file://, s3://bucket/prefix or gs://bucket/prefix") from exc
    if isinstance(fs, pafs.LocalFileSystem):
        p = str(Path(path).resolve())
        return Storage(p, p)
    parsed = urllib.parse.urlparse(text)
    return Storage(path.rstrip("/"), f"{parsed.scheme}://{path.rstrip('/')}", fs)


def check_remote_storage(store: Storage) -> Storage:
    """Write and delete a probe object under a remote ``store`` (within the FS's own timeouts)."""
    probe = store.child(f".fedrsu-write-check-{uuid.uuid4().hex[:8]}")
    try:
        store.fs.create_dir(store.path, recursive=True)
        probe.write_text("")
        store.fs.delete_file(probe.path)
    except (OSError, ValueError, pa.ArrowException) as exc:
        raise ConfigError("--storage", f"cannot write the Tune state under {store.uri}: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}; "
                                       "check the bucket, the credentials (AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY, "
                                       "GOOGLE_APPLICATION_CREDENTIALS) and the endpoint (AWS_ENDPOINT_URL_S3)") from exc
    return store


def check_storage(storage: "str | Path | Storage") -> Path | str:
    """``storage`` as a path that exists and is writable (created if missing), or a remote URI
    under which a probe object could be written and deleted."""
    store = open_storage(storage)
    if store.remote:
        return check_remote_storage(store).uri
    path = Path(store.path)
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


def check_tracking(uri: str, timeout_s: float = TRACKING_TIMEOUT_S) -> None:
    """Fail fast when the sweep cannot write to its tracking store; a new store may be created
    (:func:`fedrsu.common.tracking_store.check_tracking_store`, the same check the report makes before it reads)."""
    check_tracking_store(uri, create=True, timeout_s=timeout_s)


def claim_sweep_dir(storage: "Path | Storage", base_name: str) -> str:
    """A new directory ``storage/<base_name>`` (``-2``, ``-3``... if taken), created exclusively so
    that concurrent sweeps never share (and overwrite) one resume record; returns its name. On an
    object store (no exclusive create) a name is taken once anything exists under it."""
    if isinstance(storage, Storage) and storage.remote:
        for i in range(1, 1000):
            name = base_name if i == 1 else f"{base_name}-{i}"
            if not storage.child(name).exists():
                storage.fs.create_dir(storage.child(name).path, recursive=True)
                return name
        raise ConfigError("--storage", f"{storage.uri}: could not claim a new sweep directory for {base_name}")
    storage = Path(storage.path) if isinstance(storage, Storage) else storage
    for i in range(1, 1000):
        name = base_name if i == 1 else f"{base_name}-{i}"
        try:
            (storage / name).mkdir(parents=True, exist_ok=False)
            return name
        except FileExistsError:
            continue
    raise ConfigError("--storage", f"{storage}: could not claim a new sweep directory for {base_name}")
