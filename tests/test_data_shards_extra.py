"""Merging shard parts, and schema checks that name the file."""
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fedrsu.data.pairs import ScenePair
from fedrsu.data.shards import ShardError, merge_shards, read_shard, read_shard_schema, write_shard


def _pair(i, labelled):
    rng = np.random.default_rng(i)
    p = ScenePair(f"p{i}", rng.normal(size=(8 + i, 3)).astype(np.float32), rng.normal(size=(9, 3)).astype(np.float32))
    if labelled:
        p.flow = rng.normal(size=(8 + i, 3)).astype(np.float32)
        p.tracked1 = np.arange(8 + i) % 2 == 0
    return p


def test_merge_keeps_order_and_fills_missing_columns_with_nulls(tmp_path):
    a = write_shard(tmp_path / "a.parquet", [_pair(0, True), _pair(1, True)], client="ips300/PC1", split="test")
    b = write_shard(tmp_path / "b.parquet", [_pair(2, False)], client="ips300/PC1", split="test")
    out = merge_shards([a, b], tmp_path / "m" / "test.parquet", client="ips300/PC1", split="test", meta={"k": 1})
    shard = read_shard(out)
    assert [p.pair_id for p in shard.pairs] == ["p0", "p1", "p2"] and shard.meta == {"k": 1}
    assert shard.pairs[2].flow is None and np.array_equal(shard.pairs[1].flow, _pair(1, True).flow)
    assert not list(out.parent.glob(".tmp-*"))


def test_merge_and_schema_reader_name_the_bad_file(tmp_path):
    good = write_shard(tmp_path / "good.parquet", [_pair(0, False)], client="x", split="train")
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"not parquet at all")
    with pytest.raises(ShardError, match="junk.parquet.*not a readable Parquet"):
        merge_shards([good, junk], tmp_path / "out.parquet", client="x", split="train")
    foreign = tmp_path / "foreign.parquet"
    pq.write_table(pa.table({"pc1": [1.0]}), foreign)
    with pytest.raises(ShardError, match="foreign.parquet.*not a fedrsu shard"):
        read_shard_schema(foreign)
    old = tmp_path / "old.parquet"
    table = pq.read_table(good)
    md = dict(table.schema.metadata)
    md[b"fedrsu.schema_version"] = b"0"
    pq.write_table(table.replace_schema_metadata(md), old)
    with pytest.raises(ShardError, match="old.parquet.*schema version 0"):
        read_shard_schema(old)
    assert not (tmp_path / "out.parquet").exists()
