"""The synthetic RSU-SF: contract, labels per split, determinism, caching and parallel generation."""
import numpy as np
import pytest

from fedrsu.catalog import ALL_CLIENT_IDS, client_info
from fedrsu.config import DataConfig
from fedrsu.data.shards import read_shard
from fedrsu.data.sim.generate import GENERATOR_VERSION, generate_many, jobs_for, run_job
from fedrsu.data.sim.synthetic import CLASS_NAMES, SIZES, splits_for, synthesize_pairs
from fedrsu.data.training import sources


def test_sizes_and_splits():
    assert {"smoke", "small", "default", "paper"} <= set(SIZES)
    assert SIZES["smoke"].train_pairs < SIZES["small"].train_pairs < SIZES["default"].train_pairs
    for cid in ALL_CLIENT_IDS:
        splits = splits_for(cid, "default")
        assert splits["train"] == 200 and ("test" in splits) == client_info(cid).has_gt
    assert splits_for("dair_v2x/yizhuang02", "paper") == {"train": 976, "test": 450}
    assert splits_for("lumpi/client0", "paper") == {"train": 2400}
    with pytest.raises(KeyError, match="unknown synthetic size"):
        splits_for("lumpi/client0", "huge")


def test_training_pairs_are_unlabelled_and_eval_pairs_labelled():
    train = synthesize_pairs("dair_v2x/yizhuang06", "train", 3, size="smoke")
    test = synthesize_pairs("dair_v2x/yizhuang06", "test", 3, size="smoke")
    assert [p.pair_id for p in train] == ["train-000000", "train-000001", "train-000002"]
    for p in train:
        assert p.flow is None and p.tracked1 is None and p.tracked2 is None and p.labels1 is None
        assert p.static_prob is not None and p.static_valid is not None  # camera client
    for p in test:
        assert p.flow.shape == p.pc1.shape and p.tracked1.shape == (len(p.pc1),) and p.tracked2.shape == (len(p.pc2),)
        assert p.labels1.max() < len(CLASS_NAMES)
        assert np.all(p.flow[~p.tracked1] == 0.0), "an RSU's untracked points are static"
        assert p.static_prob is None, "camera data exists on training splits only (RSU-SF train_cam)"
    for p in train:
        assert np.all((p.static_prob >= 0) & (p.static_prob <= 1)) and p.static_valid.mean() > 0.8
    moving = np.concatenate([np.linalg.norm(p.flow, axis=1) for p in test]) > 0.05
    assert 0.01 < moving.mean() < 0.9
    lidar_only = synthesize_pairs("ips300/PC1", "test", 1, size="smoke")[0]
    assert lidar_only.static_prob is None and lidar_only.flow is not None


def test_consecutive_pairs_share_frames():
    pairs = synthesize_pairs("lumpi/client3", "train", 3, size="smoke")
    assert np.array_equal(pairs[0].pc2, pairs[1].pc1) and np.array_equal(pairs[1].pc2, pairs[2].pc1)


def test_clients_differ():
    counts = {cid: len(synthesize_pairs(cid, "train", 1, size="small")[0].pc1) for cid in ("lumpi/client2", "campus/rsu3", "ips300/PC2")}
    assert counts["ips300/PC2"] > 2 * counts["campus/rsu3"]


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    a, b, c = (jobs_for(["campus/rsu2"], "smoke", seed, tmp_path / name) for name, seed in (("a", 0), ("b", 0), ("c", 1)))
    for jobs in (a, b, c):
        for job in jobs:
            run_job(job)
    for ja, jb, jc in zip(a, b, c):
        assert ja.path.read_bytes() == jb.path.read_bytes()
        assert ja.path.read_bytes() != jc.path.read_bytes()
    shard = read_shard(a[1].path)
    assert shard.split == "test" and shard.meta["generator"] == f"fedrsu.synthetic/{GENERATOR_VERSION}"
    assert len(shard.meta["objects"]) == len(shard.pairs) and len(shard.meta["raw_points"]) == len(shard.pairs)


def test_parallel_generation_gives_the_sequential_bytes(tmp_path):
    clients = ["lumpi/client4", "vehicle/yizhuang09"]
    sequential = jobs_for(clients, "smoke", 5, tmp_path / "seq")
    for job in sequential:
        run_job(job)
    parallel = jobs_for(clients, "smoke", 5, tmp_path / "par")
    done = generate_many(parallel, workers=2)
    assert sorted(r.job.client_id for r in done) == sorted(clients)
    for s, p in zip(sequential, parallel):
        assert s.path.read_bytes() == p.path.read_bytes()
    assert generate_many(parallel, workers=2) == [], "existing shards are not regenerated"


def test_cache_lives_under_fedrsu_cache_and_is_reused(tmp_path, monkeypatch):
    monkeypatch.setenv("FEDRSU_CACHE", str(tmp_path))
    cfg = DataConfig(clients=("lumpi/client2",), unseen_clients=(), synthetic_size="smoke", seed=3)
    paths = sources.ensure_synthetic_shards(cfg, "lumpi/client2")
    assert set(paths) == {"train"}
    assert paths["train"].is_relative_to(tmp_path / "synthetic" / GENERATOR_VERSION / "smoke" / "seed3")
    mtime = paths["train"].stat().st_mtime_ns
    data = sources.load_client_data(cfg, "lumpi/client2")
    assert data.num_train == SIZES["smoke"].train_pairs and data.test == []
    assert sources.ensure_synthetic_shards(cfg, "lumpi/client2")["train"].stat().st_mtime_ns == mtime
    assert not list(paths["train"].parent.glob(".tmp-*")), "atomic writes leave no temp files"


def test_a_fixed_sensor_keeps_its_rays_so_static_returns_coincide_across_frames():
    """One ray subset and one dropout mask per sequence: a static point's ray returns in the next
    frame at the same spot, up to range noise, unless a moving actor blocks it."""
    pairs = synthesize_pairs("dair_v2x/yizhuang02", "test", 2, size="small")
    for p in pairs:
        assert p.ray1 is not None and len(p.ray1) == len(p.pc1) and len(np.unique(p.ray1)) == len(p.ray1)
        static = ~p.tracked1 & (np.linalg.norm(p.flow, axis=1) == 0)
        where = {int(r): i for i, r in enumerate(p.ray2)}
        twins = [(i, where[int(r)]) for i, r in enumerate(p.ray1) if static[i] and int(r) in where]
        assert len(twins) > 0.9 * static.sum()  # dropout and a new subset per frame would leave ~10-50 %
        a, b = np.array(twins).T
        gap = np.linalg.norm(p.pc1[a] - p.pc2[b], axis=1)
        assert np.median(gap) < 0.05 and (gap < 0.2).mean() > 0.95
    assert np.array_equal(pairs[0].ray2, pairs[1].ray1)  # consecutive pairs share a frame
