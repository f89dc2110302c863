"""Memory-mapped shards: Arrow IPC files of one pair per record batch, decoded pair by pair.

The same columns, metadata and checks as the Parquet shards (:mod:`fedrsu.data.shards`), in an
uncompressed Arrow IPC file so that :func:`open_mapped_shard` maps it (``pyarrow.memory_map``)
and reads only its footer and schema. :class:`MappedShard` is a sequence of pairs: indexing it
decodes that one pair's record batch from the mapping and validates it then (the Parquet
reader's column checks on its row, and :func:`~fedrsu.data.shards.check_pair`); nothing is cached,
so a held shard costs its mapping, and the pages the OS keeps of it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Sequence, overload

import pyarrow as pa

from fedrsu.data.pairs import ScenePair
from fedrsu.data.shards import CHECKSUM_COLUMN, CHECKSUM_TYPE, COLUMN_BY_NAME, PairError, ShardError, _ARROW_TYPES, _check_metadata, _validate, \
    check_pair, shard_table, write_atomically

__all__ = ["MappedShard", "PairView", "open_mapped_shard", "write_mapped_shard"]


def write_mapped_shard(path: str | Path, pairs: Iterable[ScenePair], *, client: str, split: str,
                       meta: dict[str, Any] | None = None) -> Path:
    """Write ``pairs`` as an Arrow IPC file, one record batch per pair, atomically; a bad pair
    raises :class:`ShardError` naming ``path`` and nothing is written."""
    path = Path(path)
    table = shard_table(path, pairs, client=client, split=split, meta=meta)

    def write(tmp: str) -> None:
        with pa.OSFile(tmp, "wb") as sink, pa.ipc.new_file(sink, table.schema) as writer:
            for batch in table.to_batches(max_chunksize=1):
                writer.write_batch(batch)

    write_atomically(path, write)
    return path


class PairView(Sequence[ScenePair]):
    """A sequence of pairs decoded on access: ``self[i]`` calls ``decode(i)``; slices are views."""

    def __init__(self, decode: Any, indices: range):
        self._decode, self._indices = decode, indices

    def __len__(self) -> int:
        return len(self._indices)

    @overload
    def __getitem__(self, i: int) -> ScenePair: ...

    @overload
    def __getitem__(self, i: slice) -> "PairView": ...

    def __getitem__(self, i):
        if isinstance(i, slice):
            return PairView(self._decode, self._indices[i])
        return self._decode(self._indices[i])


class MappedShard(PairView):
    """An open memory-mapped shard: ``len`` from the footer, ``self[i]`` decodes and checks pair ``i``."""

    def __init__(self, path: Path, source: pa.MemoryMappedFile, reader: pa.ipc.RecordBatchFileReader, client: str,
                 split: str, meta: dict[str, Any], drop: tuple[str, ...] = ()):
        self.path, self.client, self.split, self.meta, self.drop = path, client, split, meta, drop
        self.source, self._reader = source, reader
        self.decoded = 0  # pairs decoded so far (a measure of laziness)
        super().__init__(self.pair, range(reader.num_record_batches))

    def pair(self, row: int) -> ScenePair:
        try:
            batch = self._reader.get_batch(row)
        except (pa.ArrowException, OSError) as exc:
            raise ShardError(self.path, f"record batch unreadable ({exc})", row=row) from exc
        if batch.num_rows != 1:
            raise ShardError(self.path, f"holds {batch.num_rows} pairs in one record batch, expected 1 "
                                        "(not written by write_mapped_shard)", row=row)
        try:
            ids, decoded = _validate(self.path, pa.Table.from_batches([batch]))
        except ShardError as exc:
            raise ShardError(self.path, exc.detail, row=row, column=exc.column) from exc
        kwargs = {name: None if c.nulls[0] or name in self.drop else c.values[c.offsets[0]: c.offsets[1]]
                  for name, c in decoded.items()}
        pair = ScenePair(pair_id=ids[0], **kwargs)
        try:
            check_pair(pair)
        except PairError as exc:
            raise ShardError(self.path, str(exc), row=row, column=exc.field) from exc
        self.decoded += 1
        return pair


def open_mapped_shard(path: str | Path, drop: tuple[str, ...] = ()) -> MappedShard:
    """Map ``path`` and check its schema and metadata; its pairs are decoded on access.

    ``drop`` names columns to leave out of every decoded pair (e.g. ``static_prob`` of a client
    that does not use the multi-modal loss)."""
    path = Path(path)
    if not path.exists():
        raise ShardError(path, "file does not exist")
    try:
        source = pa.memory_map(str(path), "r")
        reader = pa.ipc.open_file(source)
    except (pa.ArrowException, OSError) as exc:
        raise ShardError(path, f"not a readable Arrow IPC file ({exc}); delete it to regenerate it") from exc
    client, split, meta = _check_metadata(path, reader.schema)
    for f in reader.schema:
        spec = COLUMN_BY_NAME.get(f.name)
        want = (pa.string() if f.name == "pair_id" else CHECKSUM_TYPE if f.name == CHECKSUM_COLUMN
                else _ARROW_TYPES[spec.kind] if spec else None)
        if want is None:
            raise ShardError(path, "unknown column", column=f.name)
        if not f.type.equals(want):
            raise ShardError(path, f"has type {f.type}, expected {want}", column=f.name)
    return MappedShard(path, source, reader, client, split, meta, drop)
