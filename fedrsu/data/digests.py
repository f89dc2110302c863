"""Digests of data, one function per purpose (standard library only).

- :func:`content_digest`: a file's whole content (blake2b): whether a converter source changed.
- :func:`shard_fingerprint`: a shard's size and its first and last MiB (sha256, 16 hex digits): a
  cheap identity of a possibly large shard for lineage (MLflow dataset inputs), not an integrity check.
- :func:`record_digest`: a JSON-able record (canonical JSON, sha256): a converter chunk record, a
  synthetic shard's or a population's generator recipe.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

FINGERPRINT_CHUNK = 1 << 20  # a shard fingerprint reads its size, first and last MiB (cheap on any shard size)


def content_digest(path: Path) -> str | None:
    """blake2b of a file's content, or None when it cannot be read."""
    h = hashlib.blake2b(digest_size=20)
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return None
    return h.hexdigest()


def shard_fingerprint(path: str | Path) -> str:
    """A cheap content fingerprint of a shard file: its size, first and last MiB (16 hex digits)."""
    path = Path(path)
    h = hashlib.sha256()
    size = path.stat().st_size
    h.update(str(size).encode())
    with path.open("rb") as f:
        h.update(f.read(FINGERPRINT_CHUNK))
        if size > FINGERPRINT_CHUNK:
            f.seek(max(FINGERPRINT_CHUNK, size - FINGERPRINT_CHUNK))
            h.update(f.read(FINGERPRINT_CHUNK))
    return h.hexdigest()[:16]


def record_digest(record: Any, length: int | None = None) -> str:
    """sha256 of ``record`` as canonical JSON (sorted keys, no spaces; other values by ``str``); the first
    ``length`` hex digits, or all 64."""
    body = json.dumps(record, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(body.encode()).hexdigest()[:length]
