"""Issue 18 item 1: the shard reader refuses nulls at every level, NaN/inf, mismatched lengths and
empty clouds, naming file, row, column and value; the writer refuses the same before writing;
a client that must train but has no training pair fails at start-up, naming the client.

Reader tests use files written with pyarrow directly, never through the writer.
"""
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fedrsu.config import DataConfig
from fedrsu.data.pairs import ScenePair
from fedrsu.data.shards import (SCHEMA_VERSION, NoTrainingPairsError, PairError, ShardError, check_pair, merge_shards,
                                read_shard, write_shard)
from fedrsu.data.training.sources import load_client_data
from fedrsu.fl.plan import ClientSpec
from fedrsu.rsu.client import RSUClient

from conftest import tiny_config
from shard_support import with_checksums

POINTS = pa.list_(pa.list_(pa.float32(), 3))
TYPES = {"pair_id": pa.string(), "pc1": POINTS, "pc2": POINTS, "flow": POINTS, "tracked1": pa.list_(pa.bool_()),
         "tracked2": pa.list_(pa.bool_()), "static_prob": pa.list_(pa.float32()), "static_valid": pa.list_(pa.bool_()),
         "labels1": pa.list_(pa.int8()), "ray1": pa.list_(pa.int32()), "ray2": pa.list_(pa.int32())}


def _metadata(client="lumpi/client1", split="train"):
    return {b"fedrsu.schema_version": str(SCHEMA_VERSION).encode(), b"fedrsu.client": client.encode(),
            b"fedrsu.split": split.encode(), b"fedrsu.meta": b"{}"}


def _cloud(n, start):
    return [[float(start + i / 4), float(i % 7), 1.0] for i in range(n)]


def _rows(n_rows=3, n1=1907, n2=1900):
    """Plain Python rows; point i of row r of pc1 has x = 1000 r + i / 4, so a shifted point shows."""
    return [{"pair_id": f"{r:06d}", "pc1": _cloud(n1, 1000 * r), "pc2": _cloud(n2, 1000 * r + 500),
             "flow": _cloud(n1, -1000 * r), "tracked1": [i % 2 == 0 for i in range(n1)],
             "static_prob": [0.5] * n1} for r in range(n_rows)]


def _write_raw(path, rows, row_group_size=None, **arrays):
    """Write ``rows`` as a shard with pyarrow alone; ``arrays`` replace whole columns."""
    names = [n for n in TYPES if n in rows[0]] if rows else ["pair_id", "pc1", "pc2"]
    cols = {n: arrays.get(n) or pa.array([r[n] for r in rows], type=TYPES[n]) for n in names}
    split = path.stem if path.stem in ("train", "val", "test") else "train"
    pq.write_table(with_checksums(pa.table(cols)).replace_schema_metadata(_metadata(split=split)), path,
                   row_group_size=row_group_size)
    return path


def _refused(path):
    with pytest.raises(ShardError) as err:
        read_shard(path)
    e = err.value
    assert e.path == str(path) and f"shard '{path}'" in str(e)
    return e


def test_raw_shard_reads_back_every_point_in_place(tmp_path):
    path = _write_raw(tmp_path / "good.parquet", _rows())
    shard = read_shard(path)
    for r, pair in enumerate(shard.pairs):
        assert pair.pc1.shape == (1907, 3) and pair.pc1[0, 0] == 1000 * r and pair.pc1[-1, 0] == 1000 * r + 1906 / 4


def test_one_null_point_in_pc1_is_refused_not_shifted(tmp_path):
    """The issue's exact case: one null element in pc1 used to shift 1,904 points of the pair and all of the next."""
    rows = _rows()
    rows[0]["pc1"][3] = None
    e = _refused(_write_raw(tmp_path / "null_point.parquet", rows))
    assert (e.row, e.column) == (0, "pc1")
    assert "row 0 column 'pc1': point 3 of 1907 is null" in str(e) and "re-convert the source" in str(e)


def test_a_null_in_a_later_row_group_names_the_row_of_the_file(tmp_path):
    rows = _rows(7, n1=20, n2=20)
    rows[5]["flow"][11] = None
    e = _refused(_write_raw(tmp_path / "chunks.parquet", rows, row_group_size=2))
    assert (e.row, e.column) == (5, "flow") and "point 11 of 20 is null" in str(e)


@pytest.mark.parametrize("column, value, row, message", [
    ("pc1", lambda r: r["pc1"][:4] + [[1.0, None, 2.0]] + r["pc1"][5:], 1, "point 4 has a null coordinate"),
    ("pc1", lambda r: None, 2, "is null: every pair needs pc1"),
    ("pc2", lambda r: None, 0, "is null: every pair needs pc2"),
    ("tracked1", lambda r: r["tracked1"][:9] + [None] + r["tracked1"][10:], 1, "entry 9 of 1907 is null"),
    ("static_prob", lambda r: [None] + r["static_prob"][1:], 2, "probability 0 of 1907 is null"),
    ("pair_id", lambda r: None, 1, "is null: every pair needs an id"),
])
def test_nulls_at_every_level_are_refused(tmp_path, column, value, row, message):
    rows = _rows()
    rows[row][column] = value(rows[row])
    e = _refused(_write_raw(tmp_path / "null.parquet", rows))
    assert (e.row, e.column) == (row, column) and message in str(e)


def test_a_null_optional_row_is_no_value_even_with_values_hidden_under_it(tmp_path):
    """Arrow lets a null list slot span values; they must neither be read nor shift the next rows."""
    rows = _rows(3, n1=4, n2=4)
    flat = [p for r in rows for p in r["flow"]]
    flat[4:8] = [[float("nan")] * 3] * 4  # garbage under the null slot of row 1
    flow = pa.ListArray.from_arrays(pa.array([0, 4, 8, 12], pa.int32()), pa.array(flat, pa.list_(pa.float32(), 3)),
                                    mask=pa.array([False, True, False]))
    shard = read_shard(_write_raw(tmp_path / "hidden.parquet", rows, flow=flow))
    assert shard.pairs[1].flow is None
    assert shard.pairs[2].flow[:, 0].tolist() == [-2000.0, -1999.75, -1999.5, -1999.25]


@pytest.mark.parametrize("column, row, index, bad, message", [
    ("pc1", 0, 17, [float("nan"), 0.0, 1.0], "point 17 is [nan, 0.0, 1.0]: NaN or infinite values are not allowed"),
    ("pc2", 2, 0, [1.0, float("inf"), 1.0], "point 0 is [1.0, inf, 1.0]: NaN or infinite"),
    ("flow", 1, 1906, [0.0, 0.0, float("-inf")], "point 1906 is [0.0, 0.0, -inf]: NaN or infinite"),
    ("static_prob", 1, 5, float("nan"), "probability 5 is nan: NaN or infinite"),
    ("static_prob", 2, 6, float("inf"), "probability 6 is inf: NaN or infinite"),
    ("static_prob", 0, 7, 1.25, "probability 7 is 1.25: probabilities must lie in [0, 1]"),
])
def test_nan_inf_and_out_of_range_values_are_refused_with_their_value(tmp_path, column, row, index, bad, message):
    rows = _rows()
    rows[row][column][index] = bad
    e = _refused(_write_raw(tmp_path / "nan.parquet", rows))
    assert (e.row, e.column) == (row, column) and message in str(e)


@pytest.mark.parametrize("column, row, cut, message", [
    ("flow", 1, 1, "has 1906 entries but 'pc1' has 1907 points"),
    ("tracked1", 2, -1, "has 1908 entries but 'pc1' has 1907 points"),
    ("static_prob", 0, 1907, "has 0 entries but 'pc1' has 1907 points"),
])
def test_mismatched_lengths_are_refused(tmp_path, column, row, cut, message):
    rows = _rows()
    rows[row][column] = rows[row][column][cut:] if cut > 0 else rows[row][column] + rows[row][column][cut:]
    e = _refused(_write_raw(tmp_path / "len.parquet", rows))
    assert (e.row, e.column) == (row, column) and message in str(e)


@pytest.mark.parametrize("column", ["pc1", "pc2"])
def test_an_empty_cloud_is_refused(tmp_path, column):
    rows = _rows()
    rows[1][column] = []
    if column == "pc1":
        rows[1]["flow"] = rows[1]["tracked1"] = rows[1]["static_prob"] = []
    e = _refused(_write_raw(tmp_path / "empty.parquet", rows))
    assert (e.row, e.column) == (1, column) and "point cloud is empty" in str(e)


# ---------------------------------------------------------------------------- the writer


def _pair(i=0, n1=30, n2=40):
    rng = np.random.default_rng(i)
    return ScenePair(f"{i:06d}", rng.normal(size=(n1, 3)).astype(np.float32), rng.normal(size=(n2, 3)).astype(np.float32),
                     flow=rng.normal(size=(n1, 3)).astype(np.float32), tracked1=rng.random(n1) > .5,
                     tracked2=rng.random(n2) > .5, static_prob=rng.random(n1).astype(np.float32),
                     static_valid=rng.random(n1) > .5, labels1=np.zeros(n1, np.int8),
                     ray1=np.arange(n1, dtype=np.int32), ray2=np.arange(n2, dtype=np.int32))


def _nan_at(field_name, index):
    def corrupt(p):
        getattr(p, field_name)[index] = np.nan
    return corrupt


WRITER_REFUSALS = [
    ("pc1", _nan_at("pc1", 3), "point 3 is [nan, nan, nan]: NaN or infinite"),
    ("flow", lambda p: setattr(p, "flow", np.full((30, 3), np.inf, np.float32)), "point 0 is [inf, inf, inf]"),
    ("static_prob", _nan_at("static_prob", 2), "probability 2 is nan"),
    ("static_prob", lambda p: p.static_prob.__setitem__(4, 1.5), "probability 4 is 1.5: probabilities must lie in [0, 1]"),
    ("pc1", lambda p: setattr(p, "pc1", np.zeros((0, 3), np.float32)), "point cloud is empty"),
    ("pc2", lambda p: setattr(p, "pc2", []), "point cloud is empty"),
    ("pc2", lambda p: setattr(p, "pc2", None), "is missing (None)"),
    ("flow", lambda p: setattr(p, "flow", p.flow[:-1]), "has 29 entries but 'pc1' has 30 points"),
    ("tracked2", lambda p: setattr(p, "tracked2", p.tracked1), "has 30 entries but 'pc2' has 40 points"),
    ("ray2", lambda p: setattr(p, "ray2", p.ray2[:3]), "has 3 entries but 'pc2' has 40 points"),
    ("tracked1", lambda p: setattr(p, "tracked1", np.array([True, None] * 15, dtype=object)), "entry 1 is None"),
    ("pc1", lambda p: setattr(p, "pc1", [[1.0, 2.0, 3.0], [1.0, None, 3.0]]), "point 1 is None"),
    ("labels1", lambda p: setattr(p, "labels1", ["a"] * 30), "has dtype <U1"),
    ("pc1", lambda p: setattr(p, "pc1", p.pc1[:, :2]), "has shape (30, 2), expected (n, 3) xyz"),
    ("ray1", lambda p: p.ray1.__setitem__(5, -1), "beam index 5 is -1: must lie in [0, "),
    ("ray1", lambda p: setattr(p, "ray1", np.arange(30, dtype=np.int64) + 2**31), "beam index 0 is 2147483648"),
    ("labels1", lambda p: setattr(p, "labels1", np.full(30, 300)), "label 0 is 300: must lie in [-128, 127]"),
    ("static_valid", lambda p: setattr(p, "static_valid", np.full(30, 2)), "entry 0 is 2: a mask holds booleans"),
    ("pair_id", lambda p: setattr(p, "pair_id", None), "is None, expected a string"),
    ("flow", lambda p: setattr(p, "flow", np.where(np.arange(30)[:, None] == 1, 1e39, p.flow.astype(np.float64))),
     "point 1 is [1e+39, 1e+39, 1e+39]: NaN or infinite values (as float32)"),  # finite as float64, inf once stored
    ("pc2", lambda p: setattr(p, "pc2", [[1.0, 2.0, 3.0], [1.0, 2.0]]), "is not a regular array"),
]


@pytest.mark.parametrize("column, corrupt, message", WRITER_REFUSALS)
def test_the_writer_refuses_a_bad_pair_and_writes_nothing(tmp_path, column, corrupt, message):
    good = write_shard(tmp_path / "c" / "train.parquet", [_pair(0), _pair(1)], client="c", split="train")
    before = good.read_bytes()
    bad = _pair(2)
    corrupt(bad)
    with pytest.raises(ShardError) as err:
        write_shard(good, [_pair(0), _pair(1), bad], client="c", split="train")
    e = err.value
    assert (e.path, e.row, e.column) == (str(good), 2, column)
    assert message in str(e) and "nothing was written" in str(e) and f"field '{column}'" in str(e)
    assert good.read_bytes() == before and [p.name for p in good.parent.iterdir()] == ["train.parquet"]
    fresh = tmp_path / "new" / "train.parquet"
    with pytest.raises(ShardError):
        write_shard(fresh, [bad], client="c", split="train")
    assert not fresh.parent.exists(), "a refused write creates nothing"
    with pytest.raises(PairError, match=f"field '{column}'"):
        check_pair(bad)


@pytest.mark.parametrize("column, row_edit, message", [
    ("pc1", lambda r: r["pc1"].__setitem__(3, [float("nan"), 0.0, 0.0]), "NaN or infinite"),
    ("flow", lambda r: r.__setitem__("flow", r["flow"][1:]), "entries but 'pc1' has"),
    ("pc2", lambda r: r.__setitem__("pc2", []), "point cloud is empty"),
    ("static_prob", lambda r: r["static_prob"].__setitem__(0, 1.5), "[0, 1]"),
    ("tracked1", lambda r: r["tracked1"].__setitem__(0, None), "entry 0"),
])
def test_writer_and_reader_refuse_the_same_pairs(tmp_path, column, row_edit, message):
    rows = _rows(2, n1=12, n2=10)
    row_edit(rows[1])
    assert _refused(_write_raw(tmp_path / "raw.parquet", rows)).column == column
    pair = ScenePair(rows[1]["pair_id"], *(np.array(rows[1][k], dtype=d) for k, d in (("pc1", np.float32), ("pc2", np.float32))),
                     flow=np.array(rows[1]["flow"], np.float32), tracked1=np.array(rows[1]["tracked1"]),
                     static_prob=np.array(rows[1]["static_prob"], np.float32))
    with pytest.raises(ShardError, match="nothing was written") as err:
        write_shard(tmp_path / "w.parquet", [pair], client="c", split="train")
    assert err.value.column == column and message in str(err.value)
    assert not (tmp_path / "w.parquet").exists()


def test_a_write_that_fails_after_writing_leaves_no_temp_file(tmp_path):
    dest = tmp_path / "train.parquet"
    dest.mkdir()  # the rename onto a directory fails after the whole file was written
    with pytest.raises(OSError):
        write_shard(dest, [_pair(0)], client="c", split="train")
    assert dest.is_dir() and sorted(p.name for p in tmp_path.iterdir()) == ["train.parquet"]


def test_merge_refuses_a_bad_part_and_keeps_the_old_shard(tmp_path):
    a = write_shard(tmp_path / "a.parquet", [_pair(0), _pair(1)], client="c", split="train")
    rows = _rows(2, n1=12, n2=10)
    rows[1]["flow"][2] = None
    b = _write_raw(tmp_path / "b.parquet", rows)
    out = tmp_path / "m" / "train.parquet"
    merge_shards([a], out, client="c", split="train")
    before = out.read_bytes()
    with pytest.raises(ShardError) as err:
        merge_shards([a, b], out, client="c", split="train", meta={"k": 1})
    assert (err.value.path, err.value.row, err.value.column) == (str(b), 1, "flow")
    assert out.read_bytes() == before and [p.name for p in out.parent.iterdir()] == ["train.parquet"]
    assert json.loads(pq.read_schema(out).metadata[b"fedrsu.meta"]) == {}


# ---------------------------------------------------------------------------- a client with no training pair


@pytest.fixture
def empty_train_shard(tmp_path):
    client = "lumpi/client1"
    path = tmp_path / "shards" / client / "train.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(with_checksums(pa.table({n: pa.array([], TYPES[n]) for n in ("pair_id", "pc1", "pc2")}))
                   .replace_schema_metadata(_metadata(client)), path)
    _write_raw(path.parent / "test.parquet", _rows(2, n1=8, n2=8))
    return client, path


def test_a_training_client_with_a_zero_row_shard_is_an_error_naming_it(empty_train_shard):
    client, path = empty_train_shard
    cfg = DataConfig(source="shards", shard_dir=str(path.parents[2]), clients=(client,), unseen_clients=())
    with pytest.raises(NoTrainingPairsError) as err:
        load_client_data(cfg, client)
    assert err.value.client == client and err.value.path == str(path)
    assert f"client '{client}' has no training pairs" in str(err.value) and str(path) in str(err.value)
    assert isinstance(err.value, ShardError) and isinstance(err.value, ValueError)
    assert len(load_client_data(cfg, client, need_train=False).test) == 2, "evaluation-only needs no training pair"
    path.unlink()
    assert len(load_client_data(cfg, client, need_train=False).test) == 2, "nor a training shard"
    with pytest.raises(ShardError, match=f"training shard of client '{client}' not found"):
        load_client_data(cfg, client)


def test_an_rsu_client_with_no_training_pair_fails_at_start_up(empty_train_shard):
    client, path = empty_train_shard
    cfg = tiny_config(data={"source": "shards", "shard_dir": str(path.parents[2]), "clients": [client],
                            "unseen_clients": []})
    with pytest.raises(NoTrainingPairsError, match=f"client '{client}' has no training pairs"):
        RSUClient(ClientSpec(client, (client,), client), cfg)
    assert len(RSUClient(ClientSpec(client, (), client), cfg).test_pairs) == 2  # evaluation-only starts
