"""A real Ray Tune grid tracked in a real MLflow store: one parent run, one child per trial (the session's one CLI
sweep, ``cli_sweep`` in conftest.py, which tests/test_mlflow_models.py reads too)."""
import re
from pathlib import Path

import pytest

from fedrsu.common import tracking_schema as S

from conftest import CLI_SWEEP_GROUP

pytestmark = pytest.mark.slow


@pytest.mark.xdist_group(CLI_SWEEP_GROUP)
def test_tune_grid_logs_parent_and_children_to_mlflow(cli_sweep):
    """Two trials that each reserve under half the cluster run at the same time, without deadlock."""
    import mlflow
    from mlflow.tracking import MlflowClient

    from actors.sweep_driver import STATE_FILE
    from dashboards.tables import child_runs, comparison_table

    result, project = cli_sweep.result, cli_sweep.project
    assert result.errors == [] and result.num_trials == 2 and result.finished == 2 and not result.interrupted
    assert result.tracking_uri == f"sqlite:///{project.resolve()}/mlflow.db"
    assert (Path(result.path) / STATE_FILE).exists() and Path(result.path).parent == project.resolve() / "ray_results"
    client = MlflowClient(result.tracking_uri)
    mlflow.set_tracking_uri(result.tracking_uri)  # MLflow 3.18 lists a logged model's files through the default store
    parent = client.get_run(result.parent_run_id)
    assert parent.info.status == "FINISHED" and parent.data.tags["fedrsu.kind"] == "sweep"
    assert parent.data.tags["tune_path"] == result.path and parent.data.tags["num_trials"] == "2"
    exp_runs = client.search_runs([result.experiment_id])
    assert len(exp_runs) == 3  # one parent, two children, nothing else
    children = child_runs(result.tracking_uri, result.parent_run_id)
    assert sorted(c.data.tags["algorithm"] for c in children) == ["fedavg", "local"]
    assert sorted(c.info.run_name for c in children) == ["mm-000-algorithm=fedavg", "mm-001-algorithm=local"]
    for child in children:
        tags, params = child.data.tags, child.data.params
        assert child.info.status == "FINISHED"
        assert tags["participation"] == "partial" and tags["backbone"] == "flownet3d" and tags["grid"] == "mm"
        assert (tags["M"], tags["V"], tags["seed"]) == ("0", "0", "0")
        assert params["fl.algorithm"] == tags["algorithm"] and params["fl.rounds"] == "2"
        steps = [m.step for m in client.get_metric_history(child.info.run_id, "seen/epe3d")]
        assert steps == [0, 1]
        assert [m.value for m in client.get_metric_history(child.info.run_id, S.mlflow_metric_name(S.PARTICIPATION_SAMPLED))] == [2.0, 2.0]
        top = [a.path for a in client.list_artifacts(child.info.run_id)]
        assert {"config.yaml", "client_metrics.csv", "client_metrics.json"} <= set(top)
        # the npz weights (the MLflow PyTorch model logged as "model" lists its own files here too)
        models = [a.path for a in client.list_artifacts(child.info.run_id, "model") if a.path.endswith(".npz") or a.path.startswith("model/client")]
        if tags["algorithm"] == "fedavg":
            assert models == ["model/global.npz"] and tags["fedrsu.models"] == "global"
        else:  # Local keeps no global model: each client's own
            assert models and all(m.startswith("model/client") for m in models)
        assert child.data.metrics["summary/rounds"] == 2.0
    a, b = sorted(children, key=lambda c: c.info.start_time)
    assert b.info.start_time < a.info.end_time  # both trials held their placement groups at once
    table = comparison_table(result.tracking_uri, result.parent_run_id)
    assert table.count("FINISHED") == 2 and "seen epe3d" in table and "fedavg" in table
    assert "seen epe3d moving" in table.splitlines()[0]
    reference = [ln for ln in table.splitlines() if ln.startswith("zero flow")]  # both trials score the same points
    assert len(reference) == 1 and reference[0].rstrip().endswith("reference")
    out = cli_sweep.out
    assert "[mm 00:" in out and "trials: 2 done, 0 running, 0 pending, 0 failed (of 2)" in out
    assert "done    [0] algorithm=fedavg: 2 rounds" in out
    assert re.search(r"\[[01]\] algorithm=\w+ +round [-\d]/2", out)  # a running trial's line
