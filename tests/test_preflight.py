"""The data pre-flight: before any trial starts (and in --dry-run), every client a trial needs has
its shards, readable and of the shard schema; the missing ones are named with the fixes."""
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml

from conftest import TINY_CLIENTS, TINY_UNSEEN, tiny_config_dict
from fedrsu.config import DataConfig
from fedrsu.common.configtools import ConfigError
from fedrsu.data.preflight import ClientNeed, DataPreflightError, check_client_data, require_client_data
from fedrsu.data.training.sources import ensure_synthetic_dataset, synthetic_root

ALL = [*TINY_CLIENTS, *TINY_UNSEEN]


@pytest.fixture(scope="module")
def shard_root(tmp_path_factory) -> Path:
    """Real shards of the tiny clients (the synthetic generator writes the converter's format)."""
    cache = tmp_path_factory.mktemp("cache")
    cfg = DataConfig(cache_dir=str(cache), synthetic_size="smoke")
    ensure_synthetic_dataset(cfg, ALL, workers=1)
    return synthetic_root(cfg)


def copy_root(src: Path, dst: Path, drop: tuple[str, ...] = ()) -> Path:
    shutil.copytree(src, dst)
    for rel in drop:
        p = dst / rel
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    return dst


def shards_cfg(root, **kw) -> DataConfig:
    return DataConfig(source="shards", shard_dir=str(root), clients=tuple(TINY_CLIENTS), unseen_clients=tuple(TINY_UNSEEN), **kw)


NEEDS = [ClientNeed(c, True, True) for c in TINY_CLIENTS] + [ClientNeed(c, False, True) for c in TINY_UNSEEN]


def test_complete_shards_pass_and_synthetic_needs_no_check(shard_root, tmp_path):
    assert check_client_data(shards_cfg(shard_root), NEEDS) == []
    assert check_client_data(DataConfig(), [ClientNeed("x/none", True, True)]) == []  # synthetic: generated where it runs


def test_missing_directory_is_one_problem_with_the_fixes(tmp_path):
    cfg = shards_cfg(tmp_path / "nonexistent")
    with pytest.raises(DataPreflightError) as info:
        require_client_data(cfg, NEEDS, "trial 't-000'")
    text = str(info.value)
    assert isinstance(info.value, ConfigError) and info.value.key == "data.shard_dir"
    assert "shard directory does not exist" in text and str(tmp_path / "nonexistent") in text
    assert "python -m fedrsu.data convert" in text and "data.source=synthetic" in text


def test_missing_clients_are_named_with_a_set_that_drops_them(shard_root, tmp_path):
    root = copy_root(shard_root, tmp_path / "r", drop=("ips300/PC1", "campus/rsu1/test.parquet"))
    with pytest.raises(DataPreflightError) as info:
        require_client_data(shards_cfg(root), NEEDS, "trial 't-000'")
    err = info.value
    assert sorted(p.client_id for p in err.problems) == ["campus/rsu1", "ips300/PC1"]
    text = str(err)
    assert "client 'ips300/PC1': training shard not found" in text
    assert "client 'campus/rsu1': evaluation shard (test or val) not found" in text
    assert "--set 'data.clients=[dair_v2x/yizhuang02, dair_v2x/yizhuang06]'" in text
    assert "--set 'data.unseen_clients=[]'" in text
    assert "dair_v2x/yizhuang02'" not in text.split("fix:")[0]  # the good clients are not listed as problems


def test_unreadable_wrong_schema_wrong_client_and_empty_shards(shard_root, tmp_path):
    root = copy_root(shard_root, tmp_path / "r")
    (root / "dair_v2x/yizhuang02/train.parquet").write_bytes(b"not parquet")
    pq.write_table(pa.table({"x": [1]}), root / "dair_v2x/yizhuang06/train.parquet")  # no fedrsu metadata
    shutil.copy(root / "campus/rsu1/test.parquet", root / "ips300/PC1/test.parquet")  # another client's shard
    t = pq.read_table(shard_root / "ips300/PC1/train.parquet")
    problems = {p.client_id: p for p in check_client_data(shards_cfg(root), NEEDS)}
    assert set(problems) == {"dair_v2x/yizhuang02", "dair_v2x/yizhuang06", "ips300/PC1"}
    assert "not a readable Parquet file" in problems["dair_v2x/yizhuang02"].reason
    assert "fedrsu.schema_version" in problems["dair_v2x/yizhuang06"].reason
    assert "holds client 'campus/rsu1'" in problems["ips300/PC1"].reason
    assert not any(p.missing for p in problems.values())
    empty = copy_root(shard_root, tmp_path / "e")
    pq.write_table(t.slice(0, 0), empty / "ips300/PC1/train.parquet")
    (p,) = check_client_data(shards_cfg(empty), NEEDS)
    assert p.client_id == "ips300/PC1" and "0 pairs" in p.reason


def write_grid(path: Path, shard_dir: Path, **data) -> Path:
    base = tiny_config_dict(data={"source": "shards", "shard_dir": str(shard_dir), **data})
    path.write_text(yaml.safe_dump({"name": "pf", "experiment": "fedrsu-test", "base": base,
                                    "grid": {"fl.algorithm": ["fedavg", "central"]}}))
    return path


def test_dry_run_fails_before_anything_starts(tmp_path, capsys):
    from fedrsu.sweep import main

    grid = write_grid(tmp_path / "g.yaml", tmp_path / "nonexistent")
    assert main(["--grid", str(grid), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "shard directory does not exist" in err and "(and 1 more trial(s)" in err


def test_dry_run_names_missing_clients_and_passes_when_dropped(shard_root, tmp_path, capsys):
    from fedrsu.sweep import main

    root = copy_root(shard_root, tmp_path / "r", drop=("ips300/PC1",))
    grid = write_grid(tmp_path / "g.yaml", root)
    assert main(["--grid", str(grid), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "client 'ips300/PC1': training shard not found" in err
    fix = "data.clients=[dair_v2x/yizhuang02, dair_v2x/yizhuang06]"
    assert fix in err
    assert main(["--grid", str(grid), "--dry-run", "--set", fix]) == 0
    assert "2 trials" in capsys.readouterr().out


def test_run_sweep_checks_before_ray_or_mlflow(tmp_path, monkeypatch):
    """run_sweep raises before Ray starts, before the tracking store or the Tune directory exists."""
    from actors import sweep_driver

    monkeypatch.setattr(sweep_driver, "connect_ray", lambda *a, **k: pytest.fail("Ray started"))
    grid = write_grid(tmp_path / "g.yaml", tmp_path / "nonexistent")
    with pytest.raises(DataPreflightError):
        sweep_driver.run_sweep(grid, project_dir=tmp_path)
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "ray_results").exists()
