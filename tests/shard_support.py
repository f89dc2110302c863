"""Helpers for tests that write shard files with pyarrow directly, bypassing the writer."""
import numpy as np
import pyarrow as pa

from fedrsu.data.shards import CHECKSUM_COLUMN, CHECKSUMMED, ShardError, _decode, row_checksums


def with_checksums(table: pa.Table) -> pa.Table:
    """``table`` plus its crc32 column: the true row checksums when its data decodes, else zeros
    (the reader refuses the data before it compares checksums)."""
    try:
        sums = row_checksums(*_decode("raw", table))
    except ShardError:
        sums = np.zeros((table.num_rows, len(CHECKSUMMED)), np.uint32)
    column = pa.FixedSizeListArray.from_arrays(pa.array(sums.reshape(-1), type=pa.uint32()), len(CHECKSUMMED))
    return table.append_column(CHECKSUM_COLUMN, column)


def set_point(path, column: str, row: int, point: int, xyz, row_group_size=None) -> None:
    """Rewrite shard ``path`` with point ``point`` of ``row`` of ``column`` set to ``xyz`` (metadata kept,
    checksums recomputed where the data still decodes)."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    col = table.column(column).combine_chunks()
    coords = np.array(col.flatten().flatten().to_numpy(zero_copy_only=False), np.float32).reshape(-1, 3)
    coords[int(col.offsets[row].as_py()) + point] = xyz
    new = pa.ListArray.from_arrays(col.offsets, pa.FixedSizeListArray.from_arrays(pa.array(coords.reshape(-1)), 3))
    data = table.drop_columns([CHECKSUM_COLUMN])
    data = data.set_column(data.column_names.index(column), column, new)
    pq.write_table(with_checksums(data).replace_schema_metadata(table.schema.metadata), path,
                   row_group_size=row_group_size)
