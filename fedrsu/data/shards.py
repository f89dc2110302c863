"""Parquet shards of scene-flow pairs: one file per client and split.

Layout: ``<dir>/<dataset>/<client>/<split>.parquet``; each row is one pair. Columns are
lists per row (``pc1``: list of xyz triples, ``tracked1``: list of bools, ...). The file's
schema metadata carries ``fedrsu.schema_version``, the client id and the split.
:func:`read_shard` validates the schema version, column types, per-row lengths, that
clouds are non-empty, and that every value is finite, and names the file, row and column
of the first problem it finds.
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fedrsu.data.pairs import ScenePair

SCHEMA_VERSION = 1
SPLITS = ("train", "val", "test")


class ShardError(ValueError):
    """A shard file is unreadable or violates the shard schema."""

    def __init__(self, path: str | Path, message: str, row: int | None = None, column: str | None = None):
        self.path, self.row, self.column = str(path), row, column
        where = f"shard '{path}'"
        if row is not None:
            where += f" row {row}"
        if column is not None:
            where += f" column '{column}'"
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True)
class ColumnSpec:
    name: str
    kind: str  # points | mask | prob | labels | rays
    length_of: str | None = None  # must match the per-row length of this column
    required: bool = False


COLUMNS: tuple[ColumnSpec, ...] = (
    ColumnSpec("pc1", "points", required=True),
    ColumnSpec("pc2", "points", required=True),
    ColumnSpec("flow", "points", length_of="pc1"),
    ColumnSpec("tracked1", "mask", length_of="pc1"),
    ColumnSpec("tracked2", "mask", length_of="pc2"),
    ColumnSpec("static_prob", "prob", length_of="pc1"),
    ColumnSpec("static_valid", "mask", length_of="pc1"),
    ColumnSpec("labels1", "labels", length_of="pc1"),
    ColumnSpec("ray1", "rays", length_of="pc1"),
    ColumnSpec("ray2", "rays", length_of="pc2"),
)
COLUMN_BY_NAME = {c.name: c for c in COLUMNS}
_ARROW_TYPES = {
    "points": pa.list_(pa.list_(pa.float32(), 3)),
    "mask": pa.list_(pa.bool_()),
    "prob": pa.list_(pa.float32()),
    "labels": pa.list_(pa.int8()),
    "rays": pa.list_(pa.int32()),
}
_PRIMITIVE_NUMPY = {pa.int8(): np.int8, pa.int32(): np.int32, pa.int64(): np.int64, pa.float32(): np.float32,
                    pa.float64(): np.float64}  # Arrow buffers read as numpy (list offsets and values)
_NUMPY_TYPES = {"points": np.float32, "mask": np.bool_, "prob": np.float32, "labels": np.int8, "rays": np.int32}


@dataclass
class Shard:
    path: Path
    client: str
    split: str
    pairs: list[ScenePair]
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.pairs)


def shard_path(root: str | Path, client: str, split: str) -> Path:
    return Path(root) / client / f"{split}.parquet"


def _list_array(kind: str, arrays: list[np.ndarray | None]) -> pa.Array:
    dtype = _NUMPY_TYPES[kind]
    lengths = np.array([0 if a is None else len(a) for a in arrays], dtype=np.int64)
    offsets = np.zeros(len(arrays) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    present = [np.asarray(a, dtype=dtype) for a in arrays if a is not None]
    flat = np.concatenate([a.reshape(-1) for a in present]) if present else np.zeros(0, dtype)
    mask = pa.array([a is None for a in arrays])
    if kind == "points":
        values = pa.FixedSizeListArray.from_arrays(pa.array(flat, type=pa.float32()), 3)
    else:
        values = pa.array(flat, type=_ARROW_TYPES[kind].value_type)
    return pa.ListArray.from_arrays(pa.array(offsets), values, type=_ARROW_TYPES[kind], mask=mask)


def write_shard(
    path: str | Path,
    pairs: Iterable[ScenePair],
    *,
    client: str,
    split: str,
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write ``pairs`` to ``path`` atomically (temp file + rename)."""
    pairs = list(pairs)
    if split not in SPLITS:
        raise ValueError(f"unknown split '{split}'; expected one of {SPLITS}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    columns: dict[str, pa.Array] = {"pair_id": pa.array([p.pair_id for p in pairs], type=pa.string())}
    for spec in COLUMNS:
        values = [getattr(p, spec.name) for p in pairs]
        if spec.required or any(v is not None for v in values):
            columns[spec.name] = _list_array(spec.kind, values)
    table = pa.table(columns).replace_schema_metadata(_metadata(client, split, meta))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".parquet", dir=path.parent)
    os.close(fd)
    try:
        pq.write_table(table, tmp, compression="zstd", row_group_size=64)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def _metadata(client: str, split: str, meta: dict[str, Any] | None) -> dict[bytes, bytes]:
    return {
        b"fedrsu.schema_version": str(SCHEMA_VERSION).encode(),
        b"fedrsu.client": client.encode(),
        b"fedrsu.split": split.encode(),
        b"fedrsu.meta": json.dumps(meta or {}, sort_keys=True).encode(),
    }


def _check_metadata(path: Path, schema: pa.Schema) -> tuple[str, str, dict[str, Any]]:
    md = schema.metadata or {}
    version = md.get(b"fedrsu.schema_version")
    if version is None:
        raise ShardError(path, "missing 'fedrsu.schema_version' metadata: not a fedrsu shard")
    if version.decode() != str(SCHEMA_VERSION):
        raise ShardError(path, f"schema version {version.decode()} is not supported (this fedrsu reads {SCHEMA_VERSION})")
    try:
        meta = json.loads(md.get(b"fedrsu.meta", b"{}").decode())
    except json.JSONDecodeError as exc:
        raise ShardError(path, f"metadata 'fedrsu.meta' is not valid JSON: {exc}") from exc
    return md.get(b"fedrsu.client", b"").decode(), md.get(b"fedrsu.split", b"").decode(), meta


def _column_values(path: Path, name: str, col: pa.ChunkedArray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (offsets, flat numpy values, null mask) of a list column."""
    spec = COLUMN_BY_NAME[name]
    want = _ARROW_TYPES[spec.kind]
    if not col.type.equals(want):
        raise ShardError(path, f"has type {col.type}, expected {want}", column=name)
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    nulls = _numpy(arr.is_null())
    if nulls.any() and spec.required:
        raise ShardError(path, "is null", row=int(np.argmax(nulls)), column=name)
    offsets = _numpy(arr.offsets)
    values = arr.values
    if spec.kind == "points":
        values = values.flatten()
    return offsets, _numpy(values), nulls


def _numpy(arr: pa.Array) -> np.ndarray:
    """A primitive Arrow array as numpy, read from its buffers. ``Array.to_numpy`` imports pandas
    in pyarrow 26 (~0.4 s and ~30 MiB per client actor); it remains the path for arrays with nulls."""
    if arr.null_count:
        return arr.to_numpy(zero_copy_only=False)
    data = arr.buffers()[1]
    if pa.types.is_boolean(arr.type):
        bits = np.unpackbits(np.frombuffer(data, np.uint8), bitorder="little")
        return bits[arr.offset: arr.offset + len(arr)].astype(bool)
    dtype = np.dtype(_PRIMITIVE_NUMPY[arr.type])
    return np.frombuffer(data, dtype, count=len(arr), offset=arr.offset * dtype.itemsize)


def _first_bad_row(offsets: np.ndarray, bad_index: int) -> int:
    return int(np.searchsorted(offsets, bad_index, side="right") - 1)


def read_parquet(path: Path) -> pa.Table:
    """One Parquet file as a table. ``pq.ParquetFile`` rather than ``pq.read_table``: the latter
    goes through ``pyarrow.dataset``, which imports pandas (~0.4 s and ~30 MiB in every client
    actor) to read a single file."""
    with pq.ParquetFile(path) as f:
        return f.read()


def read_shard(path: str | Path) -> Shard:
    """Read and validate one shard; raise :class:`ShardError` on the first problem."""
    path = Path(path)
    if not path.exists():
        raise ShardError(path, "file does not exist")
    try:
        table = read_parquet(path)
    except (pa.ArrowException, OSError) as exc:
        raise ShardError(path, f"not a readable Parquet file ({exc})") from exc
    client, split, meta = _check_metadata(path, table.schema)
    names = set(table.column_names)
    unknown = names - set(COLUMN_BY_NAME) - {"pair_id"}
    if unknown:
        raise ShardError(path, f"unknown columns {sorted(unknown)}", column=sorted(unknown)[0])
    for spec in COLUMNS:
        if spec.required and spec.name not in names:
            raise ShardError(path, "required column is missing", column=spec.name)
    if "pair_id" not in names:
        raise ShardError(path, "required column is missing", column="pair_id")
    n_rows = table.num_rows
    pair_ids = table.column("pair_id").to_pylist()
    lengths: dict[str, np.ndarray] = {}
    decoded: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for spec in COLUMNS:
        if spec.name not in names:
            continue
        offsets, flat, nulls = _column_values(path, spec.name, table.column(spec.name))
        lengths[spec.name] = np.diff(offsets)
        width = 3 if spec.kind == "points" else 1
        if spec.kind in ("points", "prob"):
            finite = np.isfinite(flat)
            if not finite.all():
                bad = int(np.argmin(finite)) // width
                raise ShardError(path, "contains NaN or infinite values", row=_first_bad_row(offsets, bad), column=spec.name)
        if spec.kind == "prob":
            out_of_range = (flat < 0) | (flat > 1)
            if out_of_range.any():
                bad = int(np.argmax(out_of_range))
                raise ShardError(path, "probabilities must lie in [0, 1]", row=_first_bad_row(offsets, bad), column=spec.name)
        if spec.kind == "rays" and (flat < 0).any():
            bad = int(np.argmax(flat < 0))
            raise ShardError(path, "beam indices must be non-negative", row=_first_bad_row(offsets, bad), column=spec.name)
        decoded[spec.name] = (offsets, flat.reshape(-1, 3) if width == 3 else flat, nulls)
    for name in ("pc1", "pc2"):
        empty = lengths[name] == 0
        if empty.any():
            raise ShardError(path, "point cloud is empty", row=int(np.argmax(empty)), column=name)
    for spec in COLUMNS:
        if spec.name in decoded and spec.length_of:
            nulls = decoded[spec.name][2]
            mismatch = (lengths[spec.name] != lengths[spec.length_of]) & ~nulls
            if mismatch.any():
                row = int(np.argmax(mismatch))
                raise ShardError(
                    path,
                    f"has {lengths[spec.name][row]} entries but '{spec.length_of}' has {lengths[spec.length_of][row]} points",
                    row=row,
                    column=spec.name,
                )
    pairs = []
    for row in range(n_rows):
        kwargs: dict[str, Any] = {}
        for name, (offsets, flat, nulls) in decoded.items():
            kwargs[name] = None if nulls[row] else flat[offsets[row]: offsets[row + 1]]
        pairs.append(ScenePair(pair_id=str(pair_ids[row]), **kwargs))
    return Shard(path=path, client=client, split=split, pairs=pairs, meta=meta)


def merge_shards(parts: Iterable[str | Path], path: str | Path, *, client: str, split: str,
                 meta: dict[str, Any] | None = None) -> Path:
    """Concatenate shard files (validated, in order) into one shard at ``path``, atomically.

    Parts are streamed row group by row group; a column missing from a part is filled with nulls.
    """
    parts = [Path(p) for p in parts]
    for p in parts:
        read_shard_schema(p)
    names = ["pair_id"] + [c.name for c in COLUMNS if any(c.name in pq.read_schema(p).names for p in parts)]
    fields = [pa.field("pair_id", pa.string())] + [pa.field(n, _ARROW_TYPES[COLUMN_BY_NAME[n].kind]) for n in names[1:]]
    schema = pa.schema(fields).with_metadata(_metadata(client, split, meta))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".parquet", dir=path.parent)
    os.close(fd)
    try:
        with pq.ParquetWriter(tmp, schema, compression="zstd") as writer:
            for p in parts:
                table = read_parquet(p)
                cols = [table.column(n) if n in table.column_names else pa.nulls(table.num_rows, f.type)
                        for n, f in zip(names, fields)]
                writer.write_table(pa.Table.from_arrays(cols, schema=schema), row_group_size=64)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_shard_schema(path: str | Path) -> tuple[str, str, dict[str, Any]]:
    """Check that ``path`` is a fedrsu shard of this schema version; return (client, split, meta)."""
    path = Path(path)
    try:
        schema = pq.read_schema(path)
    except (pa.ArrowException, OSError) as exc:
        raise ShardError(path, f"not a readable Parquet file ({exc})") from exc
    return _check_metadata(path, schema)
