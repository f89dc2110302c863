"""A real Ray Tune grid tracked in a real MLflow store: one parent run, one child per trial."""
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from fedrsu.grid import load_grid

from conftest import tiny_config_dict

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def write_grid(path: Path, axes: dict, **base_sections) -> Path:
    base = tiny_config_dict(**base_sections)
    base.pop("runtime")
    path.write_text(yaml.safe_dump({"name": "t", "experiment": "fedrsu-test", "base": base, "grid": axes}))
    return path


def test_tune_grid_logs_parent_and_children_to_mlflow(ray_local, tmp_path):
    from mlflow.tracking import MlflowClient

    from actors.sweep_driver import run_sweep
    from dashboards.tables import child_runs, comparison_table

    grid = write_grid(tmp_path / "g.yaml", {"fl.algorithm": ["fedavg", "local"]}, fl={"rounds": 2, "participation": 0.67})
    result = run_sweep(grid, project_dir=tmp_path, verbose=0)
    assert result.errors == [] and result.num_trials == 2
    assert result.tracking_uri == f"sqlite:///{tmp_path.resolve()}/mlflow.db"
    client = MlflowClient(result.tracking_uri)
    parent = client.get_run(result.parent_run_id)
    assert parent.info.status == "FINISHED" and parent.data.tags["fedrsu.kind"] == "sweep"
    exp_runs = client.search_runs([result.experiment_id])
    assert len(exp_runs) == 3  # one parent, two children, nothing else
    children = child_runs(result.tracking_uri, result.parent_run_id)
    assert sorted(c.data.tags["algorithm"] for c in children) == ["fedavg", "local"]
    for child in children:
        tags, params = child.data.tags, child.data.params
        assert child.info.status == "FINISHED"
        assert tags["participation"] == "partial" and tags["backbone"] == "flownet3d" and tags["grid"] == "t"
        assert params["fl.algorithm"] == tags["algorithm"] and params["fl.rounds"] == "2"
        steps = [m.step for m in client.get_metric_history(child.info.run_id, "seen/epe3d")]
        assert steps == [0, 1]
        assert [m.value for m in client.get_metric_history(child.info.run_id, "participation/sampled")] == [2.0, 2.0]
        assert "config.yaml" in [a.path for a in client.list_artifacts(child.info.run_id)]
    table = comparison_table(result.tracking_uri, result.parent_run_id)
    assert table.count("FINISHED") == 2 and "seen epe3d" in table and "fedavg" in table


def test_every_grid_file_expands_and_validates():
    for path in sorted((REPO / "sweeps").glob("*.yaml")):
        trials = load_grid(path).trials()
        assert trials and len({t.name for t in trials}) == len(trials), path


def test_cli_rejects_a_bad_grid_with_the_key_named(tmp_path):
    grid = write_grid(tmp_path / "bad.yaml", {"fl.algorithm": ["fedavg", "fedavgg"]})
    out = subprocess.run([sys.executable, "-m", "fedrsu.sweep", "--grid", str(grid), "--dry-run"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "fl.algorithm" in out.stderr and "fedavgg" in out.stderr and "trial 1" in out.stderr
    good = write_grid(tmp_path / "good.yaml", {"fl.algorithm": ["fedavg", "central"], "fl.participation": [1.0, 0.5]})
    out = subprocess.run([sys.executable, "-m", "fedrsu.sweep", "--grid", str(good), "--dry-run", "--num-cpus", "2"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "4 trials" in out.stdout and out.stdout.count("reserves") == 4
