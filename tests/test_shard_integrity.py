"""Issue 31 part 1: shards carry a checksum per row and column, so a flipped bit is an error naming
file, row and column, never silently different points; the metadata is checked on read (split,
unique pair ids); schema-1 shards (no checksums) are refused with the command that regenerates them.

Every shard here is a real one written by the synthetic generator (``run_job``, what ``synth`` runs).
"""
import random
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fedrsu.data.mapped import open_mapped_shard, write_mapped_shard
from fedrsu.data.shards import CHECKSUM_COLUMN, ShardError, merge_shards, read_shard, write_shard
from fedrsu.data.sim.generate import jobs_for, run_job

CLIENT = "dair_v2x/yizhuang02"


@pytest.fixture(scope="module")
def synth_shard(tmp_path_factory):
    """The training shard ``synth`` writes for one client (smoke size)."""
    root = tmp_path_factory.mktemp("synth")
    (job,) = [j for j in jobs_for([CLIENT], "smoke", 0, root) if j.split == "train"]
    run_job(job)
    return job.path


def _copy(src, dst):
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(src, dst)
    return dst


def _values(shard):
    return [(p.pair_id, p.pc1.tobytes(), p.pc2.tobytes(), None if p.flow is None else p.flow.tobytes())
            for p in shard.pairs]


def test_one_flipped_bit_in_a_value_is_a_checksum_error_naming_file_row_and_column(synth_shard, tmp_path):
    """pc1 rewritten with one float's lowest bit flipped (a change parquet's own checks cannot see:
    the file is re-encoded), the stored crc32 column kept."""
    table = pq.read_table(synth_shard)
    pc1 = table.column("pc1").combine_chunks()
    coords = np.array(pc1.flatten().flatten().to_numpy(zero_copy_only=False), np.float32)
    row, point = 2, 17
    index = (int(pc1.offsets[row].as_py()) + point) * 3 + 1  # the y of point 17 of row 2
    coords.view(np.uint32)[index] ^= 1
    flipped = pa.ListArray.from_arrays(pc1.offsets, pa.FixedSizeListArray.from_arrays(pa.array(coords), 3))
    bad = tmp_path / CLIENT / "train.parquet"
    bad.parent.mkdir(parents=True)
    pq.write_table(table.set_column(table.column_names.index("pc1"), "pc1", flipped), bad)
    with pytest.raises(ShardError) as err:
        read_shard(bad)
    e = err.value
    assert (e.path, e.row, e.column) == (str(bad), row, "pc1")
    assert str(e).startswith(f"shard '{bad}' row {row} column 'pc1': checksum mismatch")
    assert "python -m fedrsu.data convert" in str(e) and "python -m fedrsu.data synth" in str(e)


def test_bits_flipped_in_the_file_never_give_silently_different_values(synth_shard, tmp_path):
    """40 seeded single-bit flips inside the column chunks of the file: each read either fails
    (parquet's page checksum or decoder, or our checksum) or returns exactly the written values."""
    want = _values(read_shard(synth_shard))
    data = synth_shard.read_bytes()
    meta = pq.ParquetFile(synth_shard).metadata
    chunks = [(c.data_page_offset if c.dictionary_page_offset is None else c.dictionary_page_offset,
               c.total_compressed_size)
              for g in range(meta.num_row_groups) for c in (meta.row_group(g).column(i) for i in range(meta.num_columns))]
    rng = random.Random(31)
    failed = 0
    for k in range(40):
        start, size = rng.choice(chunks)
        pos, bit = start + rng.randrange(size), rng.randrange(8)
        corrupt = bytearray(data)
        corrupt[pos] ^= 1 << bit
        path = _copy(synth_shard, tmp_path / f"f{k}" / "train.parquet")
        path.write_bytes(bytes(corrupt))
        try:
            got = _values(read_shard(path))
        except ShardError as exc:
            assert str(path) in str(exc)
            failed += 1
        else:
            assert got == want, f"byte {pos} bit {bit}: different values read without an error"
    assert failed > 0


def test_a_flipped_bit_in_a_memory_mapped_shard_names_its_pair_and_column(synth_shard, tmp_path):
    pairs = read_shard(synth_shard).pairs
    path = write_mapped_shard(tmp_path / "m.arrow", pairs, client=CLIENT, split="train")
    data = bytearray(path.read_bytes())
    # uncompressed: the floats lie in the file as they are (pair r's pc1 is pair r-1's pc2: take pair 0's)
    assert data.count(pairs[0].pc1.tobytes()) == 1
    at = data.find(pairs[0].pc1.tobytes())
    data[at + 12 * 40 + 5] ^= 0x10  # point 40's y
    path.write_bytes(bytes(data))
    shard = open_mapped_shard(path)
    assert shard[1].pair_id == pairs[1].pair_id  # the other pairs still read
    with pytest.raises(ShardError, match=f"shard '{path}' row 0 column 'pc1': checksum mismatch"):
        shard[0]


def test_a_schema_1_shard_is_refused_with_how_to_regenerate_it(synth_shard, tmp_path):
    table = pq.read_table(synth_shard)
    md = dict(table.schema.metadata)
    md[b"fedrsu.schema_version"] = b"1"
    old = tmp_path / CLIENT / "train.parquet"
    old.parent.mkdir(parents=True)
    pq.write_table(table.drop_columns([CHECKSUM_COLUMN]).replace_schema_metadata(md), old)
    with pytest.raises(ShardError) as err:
        read_shard(old)
    text = str(err.value)
    assert "schema version 1 has no per-pair checksums" in text and str(old) in text
    assert "python -m fedrsu.data synth --out DIR --force" in text and "python -m fedrsu.data convert" in text


def test_the_split_of_the_metadata_must_be_the_files(synth_shard, tmp_path):
    moved = _copy(synth_shard, tmp_path / CLIENT / "test.parquet")  # a train shard copied over the test split
    with pytest.raises(ShardError, match=r"metadata 'fedrsu.split' is 'train' but the file is the test split"):
        read_shard(moved)
    table = pq.read_table(synth_shard)
    md = {**table.schema.metadata, b"fedrsu.split": b"training"}
    pq.write_table(table.replace_schema_metadata(md), tmp_path / "odd.parquet")
    with pytest.raises(ShardError, match=r"'fedrsu.split' is 'training', expected one of \['train', 'val', 'test'\]"):
        read_shard(tmp_path / "odd.parquet")


def test_pair_ids_are_unique_in_a_shard(synth_shard, tmp_path):
    pairs = read_shard(synth_shard).pairs
    with pytest.raises(ShardError, match=f"row 4 column 'pair_id': pair id '{pairs[1].pair_id}' repeats row 1"):
        write_shard(tmp_path / "w.parquet", pairs[:4] + [pairs[1]], client=CLIENT, split="train")
    assert not (tmp_path / "w.parquet").exists()
    table = pq.read_table(synth_shard)
    dup = pa.concat_tables([table, table.slice(1, 1)])  # checksums intact: only the id repeats
    pq.write_table(dup, tmp_path / "dup.parquet")
    with pytest.raises(ShardError, match=f"row {len(pairs)} column 'pair_id': pair id '{pairs[1].pair_id}' repeats row 1"):
        read_shard(tmp_path / "dup.parquet")


def test_the_writer_refuses_an_absurd_coordinate(synth_shard, tmp_path):
    pairs = read_shard(synth_shard).pairs
    pairs[1].pc2 = pairs[1].pc2.copy()
    pairs[1].pc2[7, 0] = 1e30
    with pytest.raises(ShardError, match=r"row 1 column 'pc2': .*point 7 is \[1\.0+\d*e\+30, .*beyond 10000 m is absurd"):
        write_shard(tmp_path / "w.parquet", pairs, client=CLIENT, split="train")
    assert not (tmp_path / "w.parquet").exists()


def test_a_merged_shard_keeps_every_rows_checksums(synth_shard, tmp_path):
    """``convert`` writes chunk parts and merges them (``merge_shards``): the checksums travel with their rows,
    also where a part lacks a column the other has (filled with nulls) and the merge reads back clean."""
    (test_job,) = [j for j in jobs_for([CLIENT], "smoke", 0, tmp_path / "t") if j.split == "test"]
    run_job(test_job)
    train, test = read_shard(synth_shard), read_shard(test_job.path)
    assert train.pairs[0].flow is None and test.pairs[0].flow is not None  # flow only in the test part
    out = merge_shards([synth_shard, test_job.path], tmp_path / "m" / "train.parquet", client=CLIENT, split="train")
    merged = read_shard(out)
    assert [p.pair_id for p in merged.pairs] == [p.pair_id for p in train.pairs + test.pairs]
    assert merged.pairs[0].flow is None and np.array_equal(merged.pairs[-1].flow, test.pairs[-1].flow)
    table = pq.read_table(out)
    md = table.schema.metadata
    row = len(train.pairs) + 1  # a row of the second part
    flow = table.column("flow").combine_chunks()
    values = np.array(flow.flatten().flatten().to_numpy(zero_copy_only=False), np.float32)
    values[int(flow.offsets[row].as_py()) * 3] += 0.5
    flipped = pa.ListArray.from_arrays(flow.offsets, pa.FixedSizeListArray.from_arrays(pa.array(values), 3),
                                       mask=flow.is_null())
    pq.write_table(table.set_column(table.column_names.index("flow"), "flow", flipped).replace_schema_metadata(md), out)
    with pytest.raises(ShardError, match=f"row {row} column 'flow': checksum mismatch"):
        read_shard(out)
