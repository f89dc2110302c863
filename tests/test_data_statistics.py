"""Data-property statistics (table + plots like the paper's fig:data) and the synth / stats commands."""
import csv

import numpy as np
import pytest

from fedrsu.data.__main__ import main
from fedrsu.data.pairs import ScenePair
from fedrsu.data.shards import write_shard
from fedrsu.data.sim.generate import jobs_for, run_job
from fedrsu.data.training.statistics import DYNAMIC_THRESHOLD, client_stats, sample_stats, write_statistics

PNG = b"\x89PNG\r\n\x1a\n"


def test_statistics_values_on_hand_made_shards(tmp_path):
    flow = np.zeros((10, 3), np.float32)
    flow[:4, 0] = 0.5  # 4 of 10 points dynamic, mean |flow| 0.2
    flow[4, 0] = DYNAMIC_THRESHOLD / 2  # slow: not dynamic
    test = ScenePair("t0", np.ones((10, 3), np.float32), np.ones((12, 3), np.float32), flow=flow)
    train = [ScenePair(f"r{i}", np.ones((n, 3), np.float32), np.ones((5, 3), np.float32)) for i, n in enumerate((20, 40))]
    write_shard(tmp_path / "ips300" / "PC2" / "test.parquet", [test], client="ips300/PC2", split="test", meta={"objects": [[3, 1, 2]]})
    write_shard(tmp_path / "ips300" / "PC2" / "train.parquet", train, client="ips300/PC2", split="train")
    write_shard(tmp_path / "lumpi" / "client1" / "train.parquet", train[:1], client="lumpi/client1", split="train")
    rows = sample_stats(tmp_path)
    assert [(r.client, r.split) for r in rows] == [("lumpi/client1", "train"), ("ips300/PC2", "train"), ("ips300/PC2", "train"),
                                                   ("ips300/PC2", "test")]
    stats = {s.client: s for s in client_stats(rows)}
    ips = stats["ips300/PC2"]
    assert (ips.index, ips.train_pairs, ips.eval_pairs, ips.points) == (13, 2, 1, 30.0)
    assert ips.mean_flow == pytest.approx((4 * 0.5 + DYNAMIC_THRESHOLD / 2) / 10) and ips.dynamic_share == pytest.approx(0.4)
    assert (ips.cars, ips.cyclists, ips.pedestrians) == (3, 1, 2)
    assert stats["lumpi/client1"].mean_flow is None and stats["lumpi/client1"].points == 20


def test_write_statistics_on_synthetic_shards(tmp_path):
    for job in jobs_for(["lumpi/client2", "campus/rsu3"], "smoke", 0, tmp_path / "shards"):
        run_job(job)
    paths = write_statistics(tmp_path / "shards", tmp_path / "stats")
    for key in ("data_properties", "class_counts"):
        assert paths[key].read_bytes()[:8] == PNG and paths[key].stat().st_size > 10_000
    with open(paths["clients"]) as f:
        clients = list(csv.DictReader(f))
    assert [c["client"] for c in clients] == ["lumpi/client2", "campus/rsu3"]
    lumpi, campus = clients
    assert lumpi["mean_flow"] == "" and float(campus["mean_flow"]) >= 0 and 0 <= float(campus["dynamic_share"]) <= 1
    assert float(lumpi["points"]) > 0 and int(campus["eval_pairs"]) == 3
    table = paths["table"].read_text()
    assert "| 9 | lumpi/client2 |" in table and "| 16 | campus/rsu3 |" in table
    with pytest.raises(FileNotFoundError, match="no shards"):
        write_statistics(tmp_path / "nothing", tmp_path / "s2")


def test_synth_and_stats_commands(tmp_path, capsys):
    out = tmp_path / "synth"
    assert main(["synth", "--profile", "smoke", "--clients", "vehicle/yizhuang10,lumpi/client2", "--out", str(out),
                 "--workers", "1"]) == 0
    text = capsys.readouterr().out
    assert "2 shards, 12 pairs" in text and "| 19 | vehicle/yizhuang10 |" in text
    assert (out / "vehicle" / "yizhuang10" / "train.parquet").exists() and (out / "stats" / "data_properties.png").exists()
    assert main(["synth", "--profile", "smoke", "--clients", "lumpi/client2", "--out", str(out), "--no-stats"]) == 0
    assert "0 shards, 0 pairs" in capsys.readouterr().out
    assert main(["stats", "--shards", str(out), "--out", str(tmp_path / "st")]) == 0
    assert (tmp_path / "st" / "clients.md").exists()
    assert main(["synth", "--clients", "nobody/x", "--out", str(out)]) == 2  # bad input: one error line, exit status 2
