"""A Tune trial whose server actor is killed mid-run restarts from its last round checkpoint,
logs into the same MLflow run, finishes every round, and ends with the weights an
uninterrupted run reaches (the checkpoint is complete: server and client control variates,
optimizer, RNG; in fl.mode async also the event clock, the buffer and the fits in flight)."""
import threading
import time

import numpy as np
import pytest

from fedrsu.common import tracking_schema as S
from fedrsu.runs.in_process import in_process_experiment
from fedrsu.runs.grid import trial_config

from conftest import tiny_config_dict

pytestmark = pytest.mark.slow

SLOW = "ips300/PC1"


def kill_server_after_first_checkpoint(ray, results_dir, killed: list, timeout_s: float = 600) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not list(results_dir.glob("*/*/checkpoint_000000")):
        time.sleep(0.1)
    for actor in ray.util.list_named_actors(all_namespaces=True):
        if actor["name"].startswith("fedrsu-server-"):
            ray.kill(ray.get_actor(actor["name"], namespace=actor["namespace"]))
            killed.append(actor["name"])


MODES = {"sync": {"algorithm": "scaffold"},
         "async": {"algorithm": "fedprox", "mode": "async", "async": {"buffer_size": 1, "concurrency": 2}}}


@pytest.mark.parametrize("mode", list(MODES))
def test_killed_trial_resumes_from_its_checkpoint_into_the_same_mlflow_run(ray_local, tmp_path, mode):
    import ray
    from mlflow.tracking import MlflowClient
    from ray import tune

    from actors.checkpoint_store import load_checkpoint
    from actors.launch import node_cpus, trial_resources
    from actors.tracking import prepare_experiment, start_parent_run
    from actors.trial import SWEEP_KEY, TRIAL_KEY, PlannedTrial, fedrsu_trial

    base = tiny_config_dict(data={"clients": ["dair_v2x/yizhuang02", SLOW], "unseen_clients": [], "num_points": 64},
                            train={"max_local_steps": 2, "batch_size": 2}, eval={"max_pairs": 1, "batch_size": 1},
                            fl={**MODES[mode], "rounds": 2},
                            # rounds of >= 3 s: the kill lands mid-round; both clients on one actor per core
                            runtime={"clients_per_actor": "auto", "inject": {"delay_s": {SLOW: 1.5}}})
    cfg = trial_config(base, {})
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    exp_id = prepare_experiment(uri, "faults", artifact_root=tmp_path / "artifacts")
    parent = start_parent_run(uri, exp_id, "sweep-faults", tags={}, params={})
    sweep = {"grid": "faults", "tracking_uri": uri, "experiment_id": exp_id, "parent_run_id": parent}
    res = trial_resources(cfg, node_cpus())
    killed: list[str] = []
    killer = threading.Thread(target=kill_server_after_first_checkpoint, args=(ray, tmp_path / "results", killed), daemon=True)
    killer.start()
    tuner = tune.Tuner(
        tune.with_resources(fedrsu_trial, tune.PlacementGroupFactory(res.bundles, strategy=res.strategy)),
        param_space={SWEEP_KEY: sweep, TRIAL_KEY: PlannedTrial(cfg, res)},
        run_config=tune.RunConfig(name="faults", storage_path=str(tmp_path / "results"), verbose=0,
                                  failure_config=tune.FailureConfig(max_failures=1)),
    )
    result = tuner.fit()[0]
    killer.join(timeout=5)
    assert killed and result.error is None and result.metrics["round"] == 1

    client = MlflowClient(uri)
    runs = client.search_runs([exp_id], filter_string=f"tags.`mlflow.parentRunId` = '{parent}'")
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"  # the restarted trial reused its run
    run_id = runs[0].info.run_id
    resumed = [m.value for m in client.get_metric_history(run_id, S.mlflow_metric_name(S.FAULT_RESUMED_FROM_ROUND))]
    assert resumed == [0, 1]  # two attempts, the second from the checkpoint after round 0
    assert sorted({m.step for m in client.get_metric_history(run_id, "seen/epe3d")}) == [0, 1]
    assert [a.path for a in client.list_artifacts(run_id, "rounds")] == ["rounds/round_0000.json", "rounds/round_0001.json"]

    final = load_checkpoint(result.checkpoint.path)
    assert final.meta["mlflow_run_id"] == run_id and final.state["round"] == 2
    reference = in_process_experiment(cfg)
    reference.run()
    for k, v in reference.state.params.items():
        assert np.allclose(final.state["params"][k], v, rtol=1e-5, atol=1e-7), k
