"""A population client's data: generated on first use, memory-mapped, decoded pair by pair, errors naming the file."""
import pickle

import numpy as np
import pyarrow as pa
import pytest

from fedrsu.fl.algorithms import build_algorithm
from fedrsu.catalog import client_info
from fedrsu.config import config_from_dict
from fedrsu.data.mapped import open_mapped_shard, write_mapped_shard
from fedrsu.data.shards import ShardError, shard_table
from fedrsu.data.sim.synthetic import synthesize_pairs
from fedrsu.data.training.population import client_seed, population_pairs, population_shard_path
from fedrsu.fl.plan import plan_clients
from fedrsu.rsu.client import RSUClient


def population_cfg(tmp_path, **population):
    return config_from_dict({"data": {"cache_dir": str(tmp_path), "num_points": 128, "population": population},
                             "model": {"preset": "tiny"}, "train": {"batch_size": 2}, "runtime": {"torch_threads": 1}})


def first(cfg, camera: bool, has_gt: bool = True) -> str:
    pop = cfg.data.population
    return next(c for c in plan_clients(cfg, build_algorithm("fedavg", {})).population
                if client_info(c, pop).camera == camera and client_info(c, pop).has_gt == has_gt)


def shards(tmp_path):
    return sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*.arrow"))


def test_a_configured_client_costs_nothing_until_a_pair_is_needed(tmp_path):
    cfg = population_cfg(tmp_path, count=30, train_pairs=5, eval_clients=2)
    plan = plan_clients(cfg, build_algorithm("fedavg", {}))
    quiet = next(s for s in plan.specs if s.train_sources and not s.eval_source)
    client = RSUClient(quiet, cfg)
    assert len(client.train_pairs) == 5 and client.planned_steps() == 3  # 5 pairs, batch 2: known without a file
    assert client.test_pairs == [] and shards(tmp_path) == []
    pair = client.train_pairs[3]
    shard = client.train_pairs.shard
    assert shards(tmp_path) == [population_shard_path(cfg.data, quiet.client_id, "train").relative_to(tmp_path)]
    assert shard.decoded == 1  # only the pair touched was decoded
    client.train_pairs[0]
    assert shard.decoded == 2 and len(shard) == 5
    shard.source.seek(0)
    mapping = shard.source.read_buffer()  # the whole file, zero-copy: the decoded points live in the mapping
    assert mapping.address <= pair.pc1.ctypes.data < mapping.address + mapping.size


def test_generated_pairs_are_the_profiles_synthetic_pairs_under_the_clients_own_seed(tmp_path):
    cfg = population_cfg(tmp_path, count=30, train_pairs=2, test_pairs=1)
    cid = first(cfg, camera=True)
    profile = client_info(cid, cfg.data.population).profile
    want = synthesize_pairs(profile, "train", 2, seed=client_seed(cfg.data, cid), size="smoke", rsu=cid)
    got = population_pairs(cfg.data, cid, "train")
    for a, b in zip(want, got):
        for name, value in a.array_fields().items():
            assert (value is None and getattr(b, name) is None) or np.array_equal(value, getattr(b, name)), name
    assert got[0].static_prob is not None and population_pairs(cfg.data, cid, "train", keep_static=False)[0].static_prob is None
    test = population_pairs(cfg.data, cid, "test")
    assert len(test) == 1 and test[0].flow is not None
    other = first(cfg, camera=False, has_gt=True)
    assert client_seed(cfg.data, other) != client_seed(cfg.data, cid)
    with pytest.raises(ValueError, match="no 'test' split"):
        population_pairs(cfg.data, first(cfg, camera=False, has_gt=False), "test")
    shard = open_mapped_shard(population_shard_path(cfg.data, cid, "train"))
    assert (shard.client, shard.split, shard.meta["profile"]) == (cid, "train", profile)
    assert pa.ipc.open_file(pa.memory_map(str(shard.path))).num_record_batches == 2  # one record batch per pair


def test_a_client_holds_its_mapping_across_pickling_and_slices_stay_lazy(tmp_path):
    cfg = population_cfg(tmp_path, count=10, train_pairs=4)
    pairs = population_pairs(cfg.data, first(cfg, camera=False, has_gt=False), "train")
    view = pairs[1:3]
    assert len(view) == 2 and pairs.shard is None
    assert view[1].pair_id == "train-000002" and pairs.shard.decoded == 1
    again = pickle.loads(pickle.dumps(pairs))  # a mapping does not travel: reopened on first use
    assert again.shard is None and again[3].pair_id == "train-000003"


def test_a_corrupt_population_shard_is_an_error_naming_the_file(tmp_path):
    cfg = population_cfg(tmp_path, count=10, train_pairs=2)
    cid = first(cfg, camera=False, has_gt=False)
    path = population_shard_path(cfg.data, cid, "train")
    population_pairs(cfg.data, cid, "train")[0]  # generated
    path.write_bytes(path.read_bytes()[:100])  # truncated
    with pytest.raises(ShardError, match="not a readable Arrow IPC file") as err:
        population_pairs(cfg.data, cid, "train")[0]
    assert err.value.path == str(path)

    pairs = synthesize_pairs("lumpi/client2", "train", 2, seed=1)
    table = shard_table(path, pairs, client=cid, split="train")
    pc1 = table.column("pc1").to_pylist()
    pc1[1][5][2] = float("nan")  # a NaN coordinate in pair 1, which write_mapped_shard would refuse
    bad = table.set_column(table.schema.get_field_index("pc1"), "pc1", pa.array(pc1, table.schema.field("pc1").type))
    with pa.OSFile(str(path), "wb") as sink, pa.ipc.new_file(sink, bad.schema) as writer:
        for batch in bad.to_batches(max_chunksize=1):
            writer.write_batch(batch)
    lazy = population_pairs(cfg.data, cid, "train")
    assert lazy[0].pair_id == "train-000000"  # the good pair still reads
    with pytest.raises(ShardError) as err:
        lazy[1]
    assert (err.value.path, err.value.row, err.value.column) == (str(path), 1, "pc1")
    assert "NaN" in str(err.value) and str(path) in str(err.value)

    write_mapped_shard(path, pairs[:1], client=cid, split="train")  # one pair where the config asks for two
    with pytest.raises(ShardError, match="holds 1 pairs .* expected 2"):
        population_pairs(cfg.data, cid, "train")[0]


def test_virtual_rsus_of_one_profile_share_its_devices_and_have_their_own_mounting():
    from fedrsu.data.sim.profiles import sensor_profile, virtual_profile

    base = sensor_profile("dair_v2x/yizhuang06")
    a, b = virtual_profile("dair_v2x/yizhuang06", "pop/00001"), virtual_profile("dair_v2x/yizhuang06", "pop/00002")
    assert a.lidar == b.lidar == base.lidar and a.camera == b.camera == base.camera
    assert len({a.mount, b.mount, base.mount}) == 3
    assert abs(a.mount.height_m - 6.0) <= 0.5 and abs(a.mount.pitch_deg - 30.0) <= 2.0  # Table 1's "~6 m, ~30 deg"
    assert virtual_profile("dair_v2x/yizhuang06", "pop/00001") == a
