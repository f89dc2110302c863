"""MLflow tracking: one parent run per sweep, one child run per trial.

The driver creates the store, the experiment and the parent run once (a fresh SQLite
store must not be initialised by several processes at once); trials then write their own
child run through ``MlflowClient`` with an explicit tracking URI, batching every call.

A trial's child run survives interruption: a restored trial passes the run id it kept in
its checkpoint (or found by its trial-id tag, ``actors.trial``), so ``--resume`` never
creates a second run per trial. Metric steps re-logged after a restore are resolved by
:func:`metric_history` (latest value per step wins). Metric keys, tags and artifact paths are
those of :mod:`fedrsu.tracking_schema`; reading runs back is ``dashboards.store``'s job.
"""
from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient

from fedrsu import tracking_schema as S
from fedrsu.configtools import flatten
from fedrsu.tracking_schema import client_metrics, client_table_csv, model_artifact

MAX_PARAM_LEN = 6000


def is_local_store(tracking_uri: str) -> bool:
    """SQLite or file stores write artifacts straight to a path; servers proxy them."""
    return tracking_uri.startswith(("sqlite:", "file:")) or "://" not in tracking_uri


def prepare_experiment(tracking_uri: str, name: str, artifact_root: str | Path | None = None) -> str:
    """Create (or find) the experiment; returns its id. Creates the store's schema once.

    ``artifact_root`` applies to local stores only; an ``mlflow server`` chooses (and serves)
    the artifact location itself, so trials on other nodes can upload through it.
    """
    client = MlflowClient(tracking_uri)
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    location = Path(artifact_root).resolve().as_uri() if artifact_root and is_local_store(tracking_uri) else None
    return client.create_experiment(name, artifact_location=location)


def start_parent_run(tracking_uri: str, experiment_id: str, run_name: str, tags: Mapping[str, str], params: Mapping[str, Any]) -> str:
    client = MlflowClient(tracking_uri)
    run = client.create_run(experiment_id, run_name=run_name, tags={**tags, S.TAG_KIND: S.KIND_SWEEP})
    log_params(client, run.info.run_id, params)
    return run.info.run_id


def reopen_parent_run(tracking_uri: str, run_id: str) -> int:
    """Mark a resumed sweep's parent run RUNNING again; returns how often it was resumed."""
    client = MlflowClient(tracking_uri)
    run = client.get_run(run_id)
    resumes = int(run.data.tags.get(S.TAG_RESUMES, "0")) + 1
    client.update_run(run_id, status="RUNNING")
    client.set_tag(run_id, S.TAG_RESUMES, str(resumes))
    return resumes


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


def metric_history(client: MlflowClient, run_id: str, key: str) -> list[tuple[int, float]]:
    """``[(step, value)]`` sorted by step, one value per step (the latest logged one)."""
    return S.latest_per_step((m.step, m.timestamp, m.value) for m in client.get_metric_history(run_id, key))


class TrialRun:
    """The MLflow child run of one trial (resumable through ``run_id``)."""

    def __init__(self, tracking_uri: str, experiment_id: str, parent_run_id: str, run_name: str,
                 tags: Mapping[str, str], params: Mapping[str, Any], run_id: str | None = None):
        self.client = MlflowClient(tracking_uri)
        self.resumed = run_id is not None
        if run_id is None:
            run = self.client.create_run(experiment_id, run_name=run_name,
                                         tags={**tags, S.TAG_PARENT_RUN: parent_run_id, S.TAG_KIND: S.KIND_TRIAL})
            run_id = run.info.run_id
            log_params(self.client, run_id, params)
        else:  # a restarted attempt: RUNNING again, and the last attempt's error no longer stands
            self.client.update_run(run_id, status="RUNNING")
            stale = self.client.get_run(run_id).data.tags.keys() & {S.TAG_ERROR, S.TAG_ERROR_DETERMINISTIC}
            for key in sorted(stale):
                self.client.delete_tag(run_id, key)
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

    def summary(self) -> dict[str, float]:
        """Whole-run figures from the logged history: best seen epe3d and its round, rounds,
        bytes moved, measured and simulated time."""
        h = lambda key: metric_history(self.client, self.run_id, key)  # noqa: E731
        out: dict[str, float] = {}
        seen = h(S.SEEN_EPE3D)
        if seen:
            best_step, best = min(seen, key=lambda sv: sv[1])
            out.update({S.SUMMARY_BEST_SEEN_EPE3D: best, S.SUMMARY_BEST_ROUND: float(best_step)})
        for key, total in S.SUMMARY_TOTALS:
            values = h(key)
            if values:
                out[total] = float(sum(v for _, v in values))
        rounds = next((r for r in map(h, S.ROUND_COUNTERS) if r), None)
        if rounds:
            out[S.SUMMARY_ROUNDS] = float(len(rounds))
        clock = h(S.TIME_SIM_CLOCK_S)
        if clock:
            out[S.SUMMARY_SIM_TIME_S] = clock[-1][1]
        return out

    def log_final(self, metrics: Mapping[str, Any], models: Mapping[str, Mapping[str, np.ndarray]] | None = None) -> None:
        """After the last round: summary metrics, the per-client metrics table (CSV + JSON) of
        ``metrics`` (the last round's flat metrics) and each model as ``model/<name>.npz``
        (``global`` for the global model, ``client/<id>`` for personal models)."""
        step = int(metrics.get(S.ROUND, 0))
        self.log_metrics(self.summary(), step=step)
        self.client.log_text(self.run_id, client_table_csv(metrics), S.CLIENT_TABLE)
        self.client.log_dict(self.run_id, client_metrics(metrics), S.CLIENT_TABLE_JSON)
        names = []
        with tempfile.TemporaryDirectory() as tmp:
            for name, params in (models or {}).items():
                if params is None:
                    continue
                path = Path(tmp) / model_artifact(name)
                path.parent.mkdir(parents=True, exist_ok=True)
                np.savez_compressed(path, **{k: np.asarray(v) for k, v in params.items()})
                self.client.log_artifact(self.run_id, str(path), str(Path(model_artifact(name)).parent))
                names.append(name)
        if names:
            self.set_tags({S.TAG_MODELS: S.models_tag(names)})

    def log_tables(self, tables: Mapping[str, str]) -> None:
        """Text artifacts by path (the client-failure and dropped-client tables; overwritten each round)."""
        for path, text in tables.items():
            self.client.log_text(self.run_id, text, path)

    def record_error(self, reason: str, deterministic: bool) -> None:
        """Why the trial failed (:data:`~fedrsu.tracking_schema.TAG_ERROR`) and whether a retry would repeat it."""
        self.set_tags({S.TAG_ERROR: reason[: S.MAX_TAG_LEN], S.TAG_ERROR_DETERMINISTIC: str(deterministic).lower()})

    def finish(self, status: str = "FINISHED") -> None:
        self.client.set_terminated(self.run_id, status=status)
