"""MLflow tracking: one parent run per sweep, one child run per trial.

The driver creates the store, the experiment and the parent run once (a fresh SQLite
store must not be initialised by several processes at once); trials then write their own
child run through ``MlflowClient`` with an explicit tracking URI, batching every call.
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Mapping

from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient

from fedrsu.configtools import flatten

MAX_PARAM_LEN = 6000


def default_tracking_uri(project_dir: str | Path) -> str:
    return f"sqlite:///{Path(project_dir).resolve() / 'mlflow.db'}"


def prepare_experiment(tracking_uri: str, name: str, artifact_root: str | Path | None = None) -> str:
    """Create (or find) the experiment; returns its id. Creates the store's schema once."""
    client = MlflowClient(tracking_uri)
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    location = Path(artifact_root).resolve().as_uri() if artifact_root else None
    return client.create_experiment(name, artifact_location=location)


def start_parent_run(tracking_uri: str, experiment_id: str, run_name: str, tags: Mapping[str, str], params: Mapping[str, Any]) -> str:
    client = MlflowClient(tracking_uri)
    run = client.create_run(experiment_id, run_name=run_name, tags={**tags, "fedrsu.kind": "sweep"})
    log_params(client, run.info.run_id, params)
    return run.info.run_id


def log_params(client: MlflowClient, run_id: str, params: Mapping[str, Any]) -> None:
    items = [Param(k, str(v)[:MAX_PARAM_LEN]) for k, v in flatten(dict(params)).items()]
    for i in range(0, len(items), 100):
        client.log_batch(run_id, params=items[i: i + 100], synchronous=True)


def numeric_metrics(metrics: Mapping[str, Any]) -> dict[str, float]:
    out = {}
    for k, v in metrics.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        if math.isfinite(v):
            out[k] = float(v)
    return out


class TrialRun:
    """The MLflow child run of one trial (resumable through ``run_id``)."""

    def __init__(self, tracking_uri: str, experiment_id: str, parent_run_id: str, run_name: str,
                 tags: Mapping[str, str], params: Mapping[str, Any], run_id: str | None = None):
        self.client = MlflowClient(tracking_uri)
        if run_id is None:
            run = self.client.create_run(experiment_id, run_name=run_name,
                                         tags={**tags, "mlflow.parentRunId": parent_run_id, "fedrsu.kind": "trial"})
            run_id = run.info.run_id
            log_params(self.client, run_id, params)
        else:
            self.client.update_run(run_id, status="RUNNING")
        self.run_id = run_id

    def log_metrics(self, metrics: Mapping[str, Any], step: int) -> None:
        ts = int(time.time() * 1000)
        items = [Metric(k, v, ts, step) for k, v in numeric_metrics(metrics).items()]
        for i in range(0, len(items), 1000):
            self.client.log_batch(self.run_id, metrics=items[i: i + 1000], synchronous=True)

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()], synchronous=True)

    def log_dict(self, data: Any, artifact_file: str) -> None:
        self.client.log_dict(self.run_id, data, artifact_file)

    def finish(self, status: str = "FINISHED") -> None:
        self.client.set_terminated(self.run_id, status=status)
