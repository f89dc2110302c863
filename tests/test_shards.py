"""Parquet shards: round trip and every validation error, naming file, row and column."""
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fedrsu.data.pairs import ScenePair
from fedrsu.data.shards import SCHEMA_VERSION, ShardError, read_shard, write_shard


def make_pair(i: int, n1: int = 50, n2: int = 60, full: bool = True) -> ScenePair:
    rng = np.random.default_rng(i)
    pair = ScenePair(pair_id=f"p{i}", pc1=rng.normal(size=(n1, 3)).astype(np.float32),
                     pc2=rng.normal(size=(n2, 3)).astype(np.float32))
    if full:
        pair.flow = rng.normal(size=(n1, 3)).astype(np.float32)
        pair.tracked1 = rng.random(n1) > 0.5
        pair.tracked2 = rng.random(n2) > 0.5
        pair.static_prob = rng.random(n1).astype(np.float32)
        pair.static_valid = rng.random(n1) > 0.2
        pair.labels1 = rng.integers(0, 4, n1).astype(np.int8)
        pair.ray1 = rng.choice(1000, n1, replace=False).astype(np.int32)
        pair.ray2 = rng.choice(1000, n2, replace=False).astype(np.int32)
    return pair


def test_round_trip_keeps_every_field(tmp_path):
    pairs = [make_pair(i, 40 + i, 30 + 2 * i) for i in range(5)]
    path = write_shard(tmp_path / "c" / "test.parquet", pairs, client="dair_v2x/yizhuang02", split="test", meta={"seed": 3})
    shard = read_shard(path)
    assert (shard.client, shard.split, shard.meta, len(shard)) == ("dair_v2x/yizhuang02", "test", {"seed": 3}, 5)
    for a, b in zip(pairs, shard.pairs):
        assert a.pair_id == b.pair_id
        for name, value in a.array_fields().items():
            got = getattr(b, name)
            assert got.dtype == value.dtype and np.array_equal(got, value), name


def test_optional_columns_absent_and_null(tmp_path):
    pairs = [make_pair(0, full=False), make_pair(1)]
    pairs[0].flow = None
    shard = read_shard(write_shard(tmp_path / "s.parquet", pairs, client="x", split="train"))
    assert shard.pairs[0].flow is None and shard.pairs[1].flow is not None
    only_points = read_shard(write_shard(tmp_path / "t.parquet", [make_pair(2, full=False)], client="x", split="train"))
    assert only_points.pairs[0].static_prob is None and only_points.pairs[0].tracked1 is None


def _rewrite(path, table):
    pq.write_table(table, path)
    return path


@pytest.fixture
def good_shard(tmp_path):
    return write_shard(tmp_path / "good.parquet", [make_pair(i) for i in range(4)], client="x", split="test")


def _set_row(table: pa.Table, column: str, row: int, values) -> pa.Table:
    col = table.column(column).to_pylist()
    col[row] = values
    idx = table.column_names.index(column)
    return table.set_column(idx, table.schema.field(column), pa.array(col, type=table.schema.field(column).type))


@pytest.mark.parametrize(
    "column, row, corrupt, message",
    [
        ("pc1", 2, lambda v: [[float("nan"), 0.0, 0.0]] + v[1:], "NaN or infinite"),
        ("flow", 1, lambda v: v[:-1] + [[0.0, float("inf"), 0.0]], "NaN or infinite"),
        ("static_prob", 3, lambda v: [1.5] + v[1:], "[0, 1]"),
        ("static_prob", 0, lambda v: [float("nan")] + v[1:], "NaN or infinite"),
        ("flow", 2, lambda v: v[:-3], "entries but 'pc1' has"),
        ("tracked2", 1, lambda v: v + [True], "entries but 'pc2' has"),
        ("pc2", 3, lambda v: [], "point cloud is empty"),
        ("ray1", 1, lambda v: [-4] + v[1:], "beam indices must be non-negative"),
        ("ray2", 0, lambda v: v[:-1], "entries but 'pc2' has"),
    ],
)
def test_row_errors_name_file_row_and_column(good_shard, column, row, corrupt, message):
    table = pq.read_table(good_shard)
    values = table.column(column).to_pylist()[row]
    bad = _set_row(table, column, row, corrupt(values)).replace_schema_metadata(table.schema.metadata)
    _rewrite(good_shard, bad)
    with pytest.raises(ShardError) as err:
        read_shard(good_shard)
    e = err.value
    assert (e.row, e.column, e.path) == (row, column, str(good_shard))
    assert message in str(e) and str(good_shard) in str(e) and f"row {row}" in str(e)


def test_file_level_errors(good_shard, tmp_path):
    table = pq.read_table(good_shard)
    md = dict(table.schema.metadata)
    with pytest.raises(ShardError, match="does not exist"):
        read_shard(tmp_path / "nope.parquet")
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"PAR1 this is not parquet")
    with pytest.raises(ShardError, match="not a readable Parquet file") as err:
        read_shard(junk)
    assert str(junk) in str(err.value)
    truncated = tmp_path / "trunc.parquet"
    truncated.write_bytes(good_shard.read_bytes()[:200])
    with pytest.raises(ShardError, match="not a readable Parquet"):
        read_shard(truncated)
    no_version = {k: v for k, v in md.items() if k != b"fedrsu.schema_version"}
    _rewrite(tmp_path / "nover.parquet", table.replace_schema_metadata(no_version))
    with pytest.raises(ShardError, match="not a fedrsu shard"):
        read_shard(tmp_path / "nover.parquet")
    _rewrite(tmp_path / "v9.parquet", table.replace_schema_metadata({**md, b"fedrsu.schema_version": b"9"}))
    with pytest.raises(ShardError, match=f"schema version 9 is not supported .*reads {SCHEMA_VERSION}"):
        read_shard(tmp_path / "v9.parquet")
    _rewrite(tmp_path / "meta.parquet", table.replace_schema_metadata({**md, b"fedrsu.meta": b"{oops"}))
    with pytest.raises(ShardError, match="not valid JSON"):
        read_shard(tmp_path / "meta.parquet")
    _rewrite(tmp_path / "nopc2.parquet", table.drop(["pc2"]).replace_schema_metadata(md))
    with pytest.raises(ShardError) as err:
        read_shard(tmp_path / "nopc2.parquet")
    assert err.value.column == "pc2" and "required column is missing" in str(err.value)
    extra = table.append_column("intensity", pa.array([[1.0]] * table.num_rows)).replace_schema_metadata(md)
    _rewrite(tmp_path / "extra.parquet", extra)
    with pytest.raises(ShardError, match="unknown columns") as err:
        read_shard(tmp_path / "extra.parquet")
    assert err.value.column == "intensity"
    f64 = pa.array([[[float(x) for x in p] for p in row] for row in table.column("pc1").to_pylist()],
                   type=pa.list_(pa.list_(pa.float64(), 3)))
    _rewrite(tmp_path / "f64.parquet", table.set_column(table.column_names.index("pc1"), "pc1", f64).replace_schema_metadata(md))
    with pytest.raises(ShardError, match="expected list") as err:
        read_shard(tmp_path / "f64.parquet")
    assert err.value.column == "pc1"


def test_a_failed_write_never_replaces_a_good_shard(good_shard):
    before = good_shard.read_bytes()
    with pytest.raises(ValueError, match="unknown split"):
        write_shard(good_shard, [make_pair(9)], client="x", split="training")
    bad = make_pair(9)
    bad.pc1 = bad.pc1[:, :2].copy()  # 2-D points cannot form xyz triples
    with pytest.raises(Exception):
        write_shard(good_shard, [bad], client="x", split="test")
    assert good_shard.read_bytes() == before
    assert sorted(p.name for p in good_shard.parent.iterdir()) == ["good.parquet"]  # no temp files left
    assert json.loads(pq.read_schema(good_shard).metadata[b"fedrsu.meta"]) == {}
