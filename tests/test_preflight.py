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
from shard_support import set_point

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


@pytest.mark.parametrize("column, row, point, xyz, shown", [
    ("pc1", 4, 11, [float("nan"), 0.0, 1.0], "point 11 is [nan, 0.0, 1.0]: NaN or infinite values are not allowed"),
    ("pc2", 1, 3, [2.0, 1e30, 0.5], "point 3 is [2.0, 1.0000000150474662e+30, 0.5]: a coordinate beyond 10000 m"),
])
def test_dry_run_reads_values_and_names_file_row_and_column(shard_root, tmp_path, capsys, column, row, point, xyz,
                                                            shown):
    """Issue 31: a NaN or an absurd coordinate fails the dry run (exit 2), not a trial after Ray started."""
    from fedrsu.sweep import main

    root = copy_root(shard_root, tmp_path / "r")
    bad = root / "ips300/PC1/train.parquet"
    set_point(bad, column, row, point, xyz)
    grid = write_grid(tmp_path / "g.yaml", root)
    assert main(["--grid", str(grid), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "error: " in err
    assert f"client 'ips300/PC1': train shard row {row} column '{column}': {shown}" in err and str(bad) in err


def test_a_large_shard_is_checked_on_a_seeded_sample_of_row_groups(shard_root, tmp_path):
    """Over the value budget, each shard is read in a sample of its row groups, the same on every run;
    a bad value in a sampled group is found and named by its row in the file."""
    from fedrsu.data.preflight import _value_plan

    root = copy_root(shard_root, tmp_path / "r")
    path = root / "ips300/PC1/train.parquet"
    set_point(path, "pc1", 0, 0, [0.0, 0.0, 0.0], row_group_size=1)  # one pair per row group
    files = [("ips300/PC1", path, "train"), ("campus/rsu1", root / "campus/rsu1/test.parquet", "test")]
    groups = pq.ParquetFile(path).num_row_groups
    budget = pq.ParquetFile(path).metadata.row_group(0).total_byte_size * 2
    plan = _value_plan(files, budget, seed=0)
    assert plan == _value_plan(files, budget, seed=0) and 1 <= len(plan[path]) < groups
    assert _value_plan(files, 1 << 40, seed=0) == {f[1]: None for f in files}  # under budget: everything
    row = plan[path][0]
    set_point(path, "pc1", row, 2, [0.0, -2e4, 0.0], row_group_size=1)
    need = [ClientNeed("ips300/PC1", True, False)]
    (p,) = check_client_data(shards_cfg(root), need, value_budget=budget)
    assert p.reason.startswith(f"train shard row {row} column 'pc1': point 2 is [0.0, -20000.0, 0.0]")
