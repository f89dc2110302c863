"""Parquet shards of scene-flow pairs: one file per client and split.

Layout: ``<dir>/<dataset>/<client>/<split>.parquet``; each row is one pair. Columns are
lists per row (``pc1``: list of xyz triples, ``tracked1``: list of bools, ...). The file's
schema metadata carries ``fedrsu.schema_version``, the client id and the split.
:func:`read_shard` validates the schema version, column types, that no value is null at any
level (a null row of a required column, a null point, a null coordinate, a null mask entry),
per-row lengths, that clouds are non-empty, and that every value is finite, and names the file,
row and column of the first problem it finds, with the offending value and its position.
:func:`write_shard` refuses the same things before it writes anything (:func:`check_pair`).

Integrity (schema version 2): every row carries a ``crc32`` column, one zlib CRC-32 per column of
:data:`CHECKSUMMED` over the bytes of that row's decoded values (0 for an absent or null value).
The writer computes it from the table it is about to write, decoded by the reader's own code; the
reader recomputes it and refuses a mismatch naming file, row and column, so a flipped bit on disk
or in a copy is an error, never silently different points. The reader also checks the metadata
(a known split, the split the file is named after) and that pair ids are unique. Shards of schema
version 1 (no checksums) are refused with the command that regenerates them.
"""
from __future__ import annotations

import json
import os
import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fedrsu.data.pairs import ScenePair

SCHEMA_VERSION = 2  # 2: per-row checksums (the crc32 column); 1 (no checksums) is refused
SPLITS = ("train", "val", "test")
MAX_ABS_COORD_M = 1e4  # |coordinate| (points and flow, metres) beyond this is absurd for a roadside sensor
_FIX = "re-convert the source (python -m fedrsu.data convert) or drop this pair"
_REGENERATE = ("regenerate it: python -m fedrsu.data convert --src RSU_SF_ROOT --dst SHARD_DIR for converted shards, "
               "python -m fedrsu.data synth --out DIR --force for synthetic ones (the synthetic cache regenerates itself)")


class ShardError(ValueError):
    """A shard file is unreadable or violates the shard schema."""

    def __init__(self, path: str | Path, message: str, row: int | None = None, column: str | None = None):
        self.path, self.row, self.column, self.detail = str(path), row, column, message
        where = f"shard '{path}'"
        if row is not None:
            where += f" row {row}"
        if column is not None:
            where += f" column '{column}'"
        super().__init__(f"{where}: {message}")


class NoTrainingPairsError(ShardError):
    """A client that must train has no usable training pair (e.g. a training shard of 0 rows)."""

    def __init__(self, path: str | Path, client: str, message: str):
        self.client = client
        super().__init__(path, message)


class PairError(ValueError):
    """A pair no shard may hold: names the pair and the field (see :func:`check_pair`)."""

    def __init__(self, pair_id: object, field_name: str, message: str):
        self.pair_id, self.field = pair_id, field_name
        super().__init__(f"pair '{pair_id}' field '{field_name}': {message}")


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
CHECKSUM_COLUMN = "crc32"
CHECKSUMMED = ("pair_id",) + tuple(c.name for c in COLUMNS)  # the order of a row's crc32 entries
CHECKSUM_TYPE = pa.list_(pa.uint32(), len(CHECKSUMMED))
_ARROW_TYPES = {
    "points": pa.list_(pa.list_(pa.float32(), 3)),
    "mask": pa.list_(pa.bool_()),
    "prob": pa.list_(pa.float32()),
    "labels": pa.list_(pa.int8()),
    "rays": pa.list_(pa.int32()),
}
_PRIMITIVE_NUMPY = {pa.int8(): np.int8, pa.int32(): np.int32, pa.int64(): np.int64, pa.uint32(): np.uint32, pa.float32(): np.float32,
                    pa.float64(): np.float64}  # Arrow buffers read as numpy (list offsets and values)
_NUMPY_TYPES = {"points": np.float32, "mask": np.bool_, "prob": np.float32, "labels": np.int8, "rays": np.int32}
_ENTRY = {"points": "point", "mask": "entry", "prob": "probability", "labels": "label", "rays": "beam index"}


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


# ---------------------------------------------------------------------------- writing


def _first(bad: np.ndarray) -> int:
    return int(np.flatnonzero(bad.reshape(len(bad), -1).any(axis=1))[0])


def _check_field(pair_id: object, spec: ColumnSpec, value: object, lengths: dict[str, int]) -> None:
    kind = spec.kind

    def fail(message: str) -> None:
        raise PairError(pair_id, spec.name, message)

    try:
        a = np.asarray(value)
    except ValueError as exc:  # ragged nested lists
        fail(f"is not a regular array ({exc})")

    if a.dtype == object and a.ndim:
        nones = [i for i, v in enumerate(a.reshape(len(a), -1).tolist()) if None in v]
        if nones:
            fail(f"{_ENTRY[kind]} {nones[0]} is None: a null inside a list would shift every later value")
    if a.dtype == object or a.dtype.kind not in "biuf":
        fail(f"has dtype {a.dtype} (a None or non-numeric value inside it?), expected {np.dtype(_NUMPY_TYPES[kind])}")
    if spec.required and not a.size:
        fail("point cloud is empty: every pair needs at least one point in pc1 and in pc2")
    if kind == "points":
        if a.ndim != 2 or a.shape[1] != 3:
            fail(f"has shape {a.shape}, expected (n, 3) xyz")
    elif a.ndim != 1:
        fail(f"has shape {a.shape}, expected one value per point")
    if spec.length_of and len(a) != lengths[spec.length_of]:
        fail(f"has {len(a)} entries but '{spec.length_of}' has {lengths[spec.length_of]} points")
    if kind in ("points", "prob"):
        with np.errstate(over="ignore"):
            stored = a.astype(np.float32, copy=False)  # what the shard will hold: 1e39 becomes inf
        finite = np.isfinite(stored)
        if not finite.all():
            i = _first(~finite)
            fail(f"{_ENTRY[kind]} {i} is {a[i].tolist()}: NaN or infinite values (as float32) are not allowed")
    if kind == "points" and (np.abs(a) > MAX_ABS_COORD_M).any():
        i = _first(np.abs(a) > MAX_ABS_COORD_M)
        fail(f"point {i} is {a[i].tolist()}: a coordinate beyond {MAX_ABS_COORD_M:g} m is absurd (wrong units or frame?)")
    if kind == "prob" and ((a < 0) | (a > 1)).any():
        i = _first((a < 0) | (a > 1))
        fail(f"probability {i} is {a[i].item()}: probabilities must lie in [0, 1]")
    if kind == "mask" and a.dtype.kind != "b" and not np.isin(a, (0, 1)).all():
        i = _first(~np.isin(a, (0, 1)))
        fail(f"entry {i} is {a[i].item()}: a mask holds booleans (or 0/1)")
    if kind in ("labels", "rays"):
        info = np.iinfo(_NUMPY_TYPES[kind])
        low = 0 if kind == "rays" else info.min
        if a.dtype.kind == "f" and len(a) and not (np.isfinite(a).all() and (a == np.round(a)).all()):
            fail("holds non-integer values, expected integers")
        bad = (a < low) | (a > info.max)
        if bad.any():
            i = _first(bad)
            fail(f"{_ENTRY[kind]} {i} is {a[i].item()}: must lie in [{low}, {info.max}]")


def check_pair(pair: ScenePair) -> None:
    """Raise :class:`PairError` (naming the pair and the field) if the reader would refuse ``pair``.

    Checks that pc1/pc2 exist and are non-empty (n, 3) clouds, that every per-point field has one
    entry per point of its cloud, and that no value is null, NaN or infinite or out of range.
    """
    if not isinstance(pair.pair_id, str):
        raise PairError(pair.pair_id, "pair_id", f"is {pair.pair_id!r}, expected a string")
    lengths: dict[str, int] = {}
    for spec in COLUMNS:
        value = getattr(pair, spec.name)
        if value is None:
            if spec.required:
                raise PairError(pair.pair_id, spec.name, "is missing (None): every pair needs pc1 and pc2")
            continue
        _check_field(pair.pair_id, spec, value, lengths)
        if spec.required:
            lengths[spec.name] = len(value)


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


def write_atomically(path: Path, write: Callable[[str], None]) -> None:
    """Call ``write(tmp)`` on a temp file beside ``path``, flush it to disk, then rename it over
    ``path``: a reader sees the old file or the whole new one, never a part."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_shard(
    path: str | Path,
    pairs: Iterable[ScenePair],
    *,
    client: str,
    split: str,
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write ``pairs`` to ``path`` atomically (temp file + rename).

    Every pair is checked first (:func:`check_pair`); a bad one raises :class:`ShardError` naming
    ``path``, the pair's row and the field, and nothing is written (an existing file stays as it was).
    """
    path = Path(path)
    table = shard_table(path, pairs, client=client, split=split, meta=meta)
    write_atomically(path, lambda tmp: pq.write_table(table, tmp, compression="zstd", row_group_size=64,
                                                                  write_page_checksum=True))
    return path


def shard_table(path: Path, pairs: Iterable[ScenePair], *, client: str, split: str,
                meta: dict[str, Any] | None = None) -> pa.Table:
    """The shard of ``pairs`` as an Arrow table (any shard file format's content); every pair is
    checked first (:func:`check_pair`), a bad one raises :class:`ShardError` naming ``path``."""
    pairs = list(pairs)
    if split not in SPLITS:
        raise ValueError(f"unknown split '{split}'; expected one of {SPLITS}")
    seen: dict[str, int] = {}
    for row, pair in enumerate(pairs):
        try:
            check_pair(pair)
        except PairError as exc:
            raise ShardError(path, f"{exc}; nothing was written", row=row, column=exc.field) from exc
        if seen.setdefault(pair.pair_id, row) != row:
            raise ShardError(path, f"pair id '{pair.pair_id}' repeats row {seen[pair.pair_id]}: pair ids are unique "
                                   "within a shard; nothing was written", row=row, column="pair_id")
    columns: dict[str, pa.Array] = {"pair_id": pa.array([p.pair_id for p in pairs], type=pa.string())}
    for spec in COLUMNS:
        values = [getattr(p, spec.name) for p in pairs]
        if spec.required or any(v is not None for v in values):
            columns[spec.name] = _list_array(spec.kind, values)
    table = pa.table(columns)
    ids, decoded = _decode(path, table)  # the reader's own decoding, so both sides hash the same bytes
    sums = row_checksums(ids, decoded)
    columns[CHECKSUM_COLUMN] = pa.FixedSizeListArray.from_arrays(pa.array(sums.reshape(-1), type=pa.uint32()),
                                                                 len(CHECKSUMMED))
    return pa.table(columns).replace_schema_metadata(_metadata(client, split, meta))


def row_checksums(ids: list[str], decoded: dict[str, "_Column"]) -> np.ndarray:
    """(rows, len(CHECKSUMMED)) uint32: zlib.crc32 of each row's decoded bytes per column (0 when
    absent or null): the pair id's UTF-8, a cloud's float32 xyz, a mask's one byte per entry, ..."""
    sums = np.zeros((len(ids), len(CHECKSUMMED)), np.uint32)
    sums[:, 0] = [zlib.crc32(i.encode()) for i in ids]
    for j, name in enumerate(CHECKSUMMED[1:], 1):
        c = decoded.get(name)
        if c is not None:
            values, offsets = c.values, c.offsets.tolist()
            sums[:, j] = [zlib.crc32(values[a:b]) for a, b in zip(offsets[:-1], offsets[1:])]
    return sums


def _metadata(client: str, split: str, meta: dict[str, Any] | None) -> dict[bytes, bytes]:
    return {
        b"fedrsu.schema_version": str(SCHEMA_VERSION).encode(),
        b"fedrsu.client": client.encode(),
        b"fedrsu.split": split.encode(),
        b"fedrsu.meta": json.dumps(meta or {}, sort_keys=True).encode(),
    }


# ---------------------------------------------------------------------------- reading


def _check_metadata(path: Path, schema: pa.Schema) -> tuple[str, str, dict[str, Any]]:
    md = schema.metadata or {}
    version = md.get(b"fedrsu.schema_version")
    if version is None:
        raise ShardError(path, "missing 'fedrsu.schema_version' metadata: not a fedrsu shard")
    if version.decode() == "1":
        raise ShardError(path, f"schema version 1 has no per-pair checksums, so its values cannot be trusted and this "
                               f"fedrsu (schema version {SCHEMA_VERSION}) does not read it; {_REGENERATE}")
    if version.decode() != str(SCHEMA_VERSION):
        raise ShardError(path, f"schema version {version.decode()} is not supported (this fedrsu reads {SCHEMA_VERSION})")
    try:
        meta = json.loads(md.get(b"fedrsu.meta", b"{}").decode())
    except json.JSONDecodeError as exc:
        raise ShardError(path, f"metadata 'fedrsu.meta' is not valid JSON: {exc}") from exc
    split = md.get(b"fedrsu.split", b"").decode()
    if split not in SPLITS:
        raise ShardError(path, f"metadata 'fedrsu.split' is '{split}', expected one of {list(SPLITS)}; {_REGENERATE}")
    if path.stem in SPLITS and path.stem != split:
        raise ShardError(path, f"metadata 'fedrsu.split' is '{split}' but the file is the {path.stem} split "
                               f"({path.name}): a shard copied to the wrong name?")
    return md.get(b"fedrsu.client", b"").decode(), split, meta


def _numpy(arr: pa.Array) -> np.ndarray:
    """A null-free primitive Arrow array as numpy, read from its buffers. ``Array.to_numpy`` imports
    pandas in pyarrow 26 (~0.4 s and ~30 MiB per client actor)."""
    assert not arr.null_count, "callers refuse nulls first"
    data = arr.buffers()[1]
    if not len(arr) or data is None:
        return np.zeros(len(arr), bool if pa.types.is_boolean(arr.type) else _PRIMITIVE_NUMPY[arr.type])
    if pa.types.is_boolean(arr.type):
        bits = np.unpackbits(np.frombuffer(data, np.uint8), bitorder="little")
        return bits[arr.offset: arr.offset + len(arr)].astype(bool)
    dtype = np.dtype(_PRIMITIVE_NUMPY[arr.type])
    return np.frombuffer(data, dtype, count=len(arr), offset=arr.offset * dtype.itemsize)


def _first_null(arr: pa.Array) -> int:
    return int(np.argmax(_numpy(arr.is_null())))


def _row_of(offsets: np.ndarray, index: int) -> tuple[int, int]:
    """(row, position inside the row) of entry ``index`` of a flattened list column."""
    row = int(np.searchsorted(offsets, index, side="right") - 1)
    return row, index - int(offsets[row])


@dataclass
class _Column:
    offsets: np.ndarray  # (rows + 1,) into ``values``; null rows are empty
    values: np.ndarray  # flat values, (n, 3) for points
    nulls: np.ndarray  # (rows,) bool: the row has no value for this column


def _read_column(path: Path, spec: ColumnSpec, col: pa.ChunkedArray) -> _Column:
    """Decode one list column, refusing a null at any level and NaN/inf/out-of-range values."""
    name, kind = spec.name, spec.kind
    want = _ARROW_TYPES[kind]
    if not col.type.equals(want):
        raise ShardError(path, f"has type {col.type}, expected {want}", column=name)
    if isinstance(col, pa.ChunkedArray):  # one chunk as it is: a memory-mapped shard's values stay in the mapping
        arr = col.chunk(0) if col.num_chunks == 1 else col.combine_chunks()
    else:
        arr = col
    if arr.null_count and spec.required:
        raise ShardError(path, f"is null: every pair needs {name}; {_FIX}", row=_first_null(arr), column=name)
    nulls = _numpy(arr.is_null())
    lengths = np.diff(_numpy(arr.offsets)).astype(np.int64)  # pc.fill_null would import pandas (see _numpy)
    lengths[nulls] = 0  # a null row may span values; flatten() below skips them
    offsets = np.zeros(len(arr) + 1, dtype=np.int64)
    np.cumsum(lengths, out=offsets[1:])
    flat = arr.flatten()  # the values of the non-null rows, in order (skips values hidden under null rows)
    if flat.null_count:
        row, pos = _row_of(offsets, _first_null(flat))
        raise ShardError(path, f"{_ENTRY[kind]} {pos} of {lengths[row]} is null (a null inside a list would shift "
                               f"every later value); {_FIX}", row=row, column=name)
    if kind == "points":
        coords = flat.flatten()
        if coords.null_count:
            row, pos = _row_of(offsets, _first_null(coords) // 3)
            raise ShardError(path, f"point {pos} has a null coordinate; {_FIX}", row=row, column=name)
        values = _numpy(coords).reshape(-1, 3)
    else:
        values = _numpy(flat)

    def fail(bad: np.ndarray, message: str) -> None:
        row, pos = _row_of(offsets, _first(bad))
        value = values[offsets[row] + pos].tolist()
        raise ShardError(path, f"{_ENTRY[kind]} {pos} is {value}: {message}; {_FIX}", row=row, column=name)

    if kind in ("points", "prob"):
        finite = np.isfinite(values)
        if not finite.all():
            fail(~finite, "NaN or infinite values are not allowed")
    if kind == "points":
        absurd = np.abs(values) > MAX_ABS_COORD_M
        if absurd.any():
            fail(absurd, f"a coordinate beyond {MAX_ABS_COORD_M:g} m is absurd (wrong units or frame?)")
    if kind == "prob":
        out_of_range = (values < 0) | (values > 1)
        if out_of_range.any():
            fail(out_of_range, "probabilities must lie in [0, 1]")
    if kind == "rays":
        negative = values < 0
        if negative.any():
            fail(negative, "beam indices must be non-negative")
    return _Column(offsets, values, nulls)


def _validate(path: Path, table: pa.Table) -> tuple[list[str], dict[str, _Column]]:
    """Check a shard's columns, rows and checksums; return its pair ids and decoded columns."""
    has_sums = CHECKSUM_COLUMN in table.column_names
    ids, decoded = _decode(path, table.drop_columns([CHECKSUM_COLUMN]) if has_sums else table)
    if not has_sums:
        raise ShardError(path, f"required column is missing (every shard of schema version {SCHEMA_VERSION} has one); "
                               f"{_REGENERATE}", column=CHECKSUM_COLUMN)
    col = table.column(CHECKSUM_COLUMN)
    if not col.type.equals(CHECKSUM_TYPE):
        raise ShardError(path, f"has type {col.type}, expected {CHECKSUM_TYPE}", column=CHECKSUM_COLUMN)
    arr = col.combine_chunks()
    if arr.null_count or arr.values.null_count:
        raise ShardError(path, f"is null: every row has its checksums; {_REGENERATE}", column=CHECKSUM_COLUMN,
                         row=_first_null(arr) if arr.null_count else None)
    stored = _numpy(arr.flatten()).reshape(len(arr), len(CHECKSUMMED))
    actual = row_checksums(ids, decoded)
    bad = stored != actual
    if bad.any():
        row, j = (int(k) for k in np.argwhere(bad)[0])
        raise ShardError(path, f"checksum mismatch: the stored values are not those written (crc32 "
                               f"{actual[row, j]:08x}, written {stored[row, j]:08x}): the file is "
                               f"corrupt (a flipped bit on disk or in a copy); {_REGENERATE}",
                         row=row, column=CHECKSUMMED[j])
    return ids, decoded


def _decode(path: Path, table: pa.Table) -> tuple[list[str], dict[str, _Column]]:
    """Check a shard's data columns and rows (not its checksums); return its pair ids and decoded columns."""
    names = set(table.column_names)
    unknown = names - set(COLUMN_BY_NAME) - {"pair_id"}
    if unknown:
        raise ShardError(path, f"unknown columns {sorted(unknown)}", column=sorted(unknown)[0])
    for spec in COLUMNS:
        if spec.required and spec.name not in names:
            raise ShardError(path, "required column is missing", column=spec.name)
    if "pair_id" not in names:
        raise ShardError(path, "required column is missing", column="pair_id")
    ids = table.column("pair_id")
    if not ids.type.equals(pa.string()):
        raise ShardError(path, f"has type {ids.type}, expected string", column="pair_id")
    if ids.null_count:
        raise ShardError(path, f"is null: every pair needs an id; {_FIX}", row=_first_null(ids.combine_chunks()),
                         column="pair_id")
    ids_list = ids.to_pylist()
    if len(set(ids_list)) != len(ids_list):
        first: dict[str, int] = {}
        row = next(r for r, i in enumerate(ids_list) if first.setdefault(i, r) != r)
        raise ShardError(path, f"pair id '{ids_list[row]}' repeats row {first[ids_list[row]]}: pair ids are unique "
                               f"within a shard; {_FIX}", row=row, column="pair_id")
    decoded = {spec.name: _read_column(path, spec, table.column(spec.name)) for spec in COLUMNS if spec.name in names}
    lengths = {name: np.diff(c.offsets) for name, c in decoded.items()}
    for name in ("pc1", "pc2"):
        empty = lengths[name] == 0
        if empty.any():
            raise ShardError(path, f"point cloud is empty; {_FIX}", row=int(np.argmax(empty)), column=name)
    for spec in COLUMNS:
        if spec.name in decoded and spec.length_of:
            mismatch = (lengths[spec.name] != lengths[spec.length_of]) & ~decoded[spec.name].nulls
            if mismatch.any():
                row = int(np.argmax(mismatch))
                raise ShardError(
                    path,
                    f"has {lengths[spec.name][row]} entries but '{spec.length_of}' has {lengths[spec.length_of][row]} "
                    f"points; {_FIX}",
                    row=row,
                    column=spec.name,
                )
    return ids_list, decoded


def read_parquet(path: Path) -> pa.Table:
    """One Parquet file as a table. ``pq.ParquetFile`` rather than ``pq.read_table``: the latter
    goes through ``pyarrow.dataset``, which imports pandas (~0.4 s and ~30 MiB in every client
    actor) to read a single file."""
    with pq.ParquetFile(path, page_checksum_verification=True) as f:
        return f.read()


def _read_table(path: Path) -> pa.Table:
    if not path.exists():
        raise ShardError(path, "file does not exist")
    try:
        return read_parquet(path)
    except (pa.ArrowException, OSError) as exc:
        raise ShardError(path, f"not a readable Parquet file ({exc})") from exc


def read_shard(path: str | Path) -> Shard:
    """Read and validate one shard; raise :class:`ShardError` on the first problem."""
    path = Path(path)
    table = _read_table(path)
    client, split, meta = _check_metadata(path, table.schema)
    pair_ids, decoded = _validate(path, table)
    pairs = []
    for row, pair_id in enumerate(pair_ids):
        kwargs: dict[str, Any] = {}
        for name, c in decoded.items():
            kwargs[name] = None if c.nulls[row] else c.values[c.offsets[row]: c.offsets[row + 1]]
        pairs.append(ScenePair(pair_id=pair_id, **kwargs))
    return Shard(path=path, client=client, split=split, pairs=pairs, meta=meta)


def merge_shards(parts: Iterable[str | Path], path: str | Path, *, client: str, split: str,
                 meta: dict[str, Any] | None = None) -> Path:
    """Concatenate shard files (validated, in order) into one shard at ``path``, atomically.

    Every part is validated like :func:`read_shard` first, so the merged shard is one the reader
    accepts. Parts are written row group by row group; a column missing from a part is filled with nulls.
    """
    parts = [Path(p) for p in parts]
    for p in parts:
        read_shard_schema(p)
    names = ["pair_id"] + [c.name for c in COLUMNS if any(c.name in pq.read_schema(p).names for p in parts)]
    fields = [pa.field("pair_id", pa.string())] + [pa.field(n, _ARROW_TYPES[COLUMN_BY_NAME[n].kind]) for n in names[1:]]
    names.append(CHECKSUM_COLUMN)  # row checksums travel with their rows (an absent column's entries are 0 already)
    fields.append(pa.field(CHECKSUM_COLUMN, CHECKSUM_TYPE))
    schema = pa.schema(fields).with_metadata(_metadata(client, split, meta))
    def write(tmp: str) -> None:
        with pq.ParquetWriter(tmp, schema, compression="zstd", write_page_checksum=True) as writer:
            for p in parts:  # one part in memory at a time; a bad part aborts before the rename
                table = _read_table(p)
                _validate(p, table)
                cols = [table.column(n) if n in table.column_names else pa.nulls(table.num_rows, f.type)
                        for n, f in zip(names, fields)]
                writer.write_table(pa.Table.from_arrays(cols, schema=schema), row_group_size=64)

    write_atomically(Path(path), write)
    return Path(path)


def read_shard_schema(path: str | Path) -> tuple[str, str, dict[str, Any]]:
    """Check that ``path`` is a fedrsu shard of this schema version; return (client, split, meta)."""
    path = Path(path)
    try:
        schema = pq.read_schema(path)
    except (pa.ArrowException, OSError) as exc:
        raise ShardError(path, f"not a readable Parquet file ({exc})") from exc
    return _check_metadata(path, schema)


def check_shard_values(path: str | Path, row_groups: Iterable[int] | None = None) -> int:
    """Read and validate row groups of a Parquet shard (all when ``row_groups`` is None) as
    :func:`read_shard` would, one group in memory at a time; return the rows checked. A problem
    raises :class:`ShardError` naming the row of the file (not of the group). Pair ids are checked
    for uniqueness across the groups read."""
    path = Path(path)
    if not path.exists():
        raise ShardError(path, "file does not exist")
    try:
        with pq.ParquetFile(path, page_checksum_verification=True) as f:
            _check_metadata(path, f.schema_arrow)
            sizes = [f.metadata.row_group(g).num_rows for g in range(f.num_row_groups)]
            starts = np.concatenate([[0], np.cumsum(sizes)]).astype(int).tolist()
            seen: dict[str, int] = {}
            checked = 0
            for g in range(f.num_row_groups) if row_groups is None else sorted(set(row_groups)):
                table = f.read_row_group(g)
                try:
                    ids, _ = _validate(path, table)
                except ShardError as exc:
                    row = None if exc.row is None else exc.row + starts[g]
                    raise ShardError(path, exc.detail, row=row, column=exc.column) from exc
                for r, pair_id in enumerate(ids, starts[g]):
                    if seen.setdefault(pair_id, r) != r:
                        raise ShardError(path, f"pair id '{pair_id}' repeats row {seen[pair_id]}: pair ids are unique "
                                               f"within a shard; {_FIX}", row=r, column="pair_id")
                checked += len(ids)
            return checked
    except (pa.ArrowException, OSError) as exc:
        raise ShardError(path, f"not a readable Parquet file ({exc})") from exc
