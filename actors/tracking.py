"""MLflow tracking: one parent run per sweep, one child run per trial.

The driver creates the store, the experiment and the parent run once (a fresh SQLite
store must not be initialised by several processes at once); trials then write their own
child run through ``MlflowClient`` with an explicit tracking URI, batching every call.

A trial's child run survives interruption: a restored trial passes the run id it kept in
its checkpoint (or found by its trial-id tag, ``actors.trial``), so ``--resume`` never
creates a second run per trial. Metric steps re-logged after a restore are resolved by
:func:`metric_history` (latest value per step wins).
"""
from __future__ import annotations

import csv
import io
import math
import tempfile
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient

from fedrsu.configtools import flatten
from fedrsu.evaluate import client_metrics

MAX_PARAM_LEN = 6000
CLIENT_TABLE = "client_metrics.csv"
MODEL_DIR = "model"


def default_tracking_uri(project_dir: str | Path) -> str:
    return f"sqlite:///{Path(project_dir).resolve() / 'mlflow.db'}"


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
    run = client.create_run(experiment_id, run_name=run_name, tags={**tags, "fedrsu.kind": "sweep"})
    log_params(client, run.info.run_id, params)
    return run.info.run_id


def reopen_parent_run(tracking_uri: str, run_id: str) -> int:
    """Mark a resumed sweep's parent run RUNNING again; returns how often it was resumed."""
    client = MlflowClient(tracking_uri)
    run = client.get_run(run_id)
    resumes = int(run.data.tags.get("fedrsu.resumes", "0")) + 1
    client.update_run(run_id, status="RUNNING")
    client.set_tag(run_id, "fedrsu.resumes", str(resumes))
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
    latest: dict[int, tuple[int, float]] = {}
    for m in client.get_metric_history(run_id, key):
        if m.step not in latest or m.timestamp >= latest[m.step][0]:
            latest[m.step] = (m.timestamp, m.value)
    return [(s, latest[s][1]) for s in sorted(latest)]


def client_table_csv(metrics: Mapping[str, Any]) -> str:
    """The per-client metrics of one round's flat metrics as CSV (one row per client)."""
    per_client = client_metrics(metrics)
    names = sorted({k for m in per_client.values() for k in m})
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["client", *names])
    for cid in sorted(per_client):
        w.writerow([cid, *(f"{per_client[cid][n]:.6g}" if n in per_client[cid] else "" for n in names)])
    return buf.getvalue()


def read_client_table(text: str) -> dict[str, dict[str, float]]:
    rows = list(csv.DictReader(io.StringIO(text)))
    return {r["client"]: {k: float(v) for k, v in r.items() if k != "client" and v != ""} for r in rows}


def model_artifact(name: str) -> str:
    """Artifact path of a logged model: ``global`` -> ``model/global.npz``."""
    return f"{MODEL_DIR}/{name}.npz"


class TrialRun:
    """The MLflow child run of one trial (resumable through ``run_id``)."""

    def __init__(self, tracking_uri: str, experiment_id: str, parent_run_id: str, run_name: str,
                 tags: Mapping[str, str], params: Mapping[str, Any], run_id: str | None = None):
        self.client = MlflowClient(tracking_uri)
        self.resumed = run_id is not None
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

    def summary(self) -> dict[str, float]:
        """Whole-run figures from the logged history: best seen epe3d and its round, rounds,
        bytes moved, measured and simulated time."""
        h = lambda key: metric_history(self.client, self.run_id, key)  # noqa: E731
        out: dict[str, float] = {}
        seen = h("seen/epe3d")
        if seen:
            best_step, best = min(seen, key=lambda sv: sv[1])
            out.update({"summary/best_seen_epe3d": best, "summary/best_round": float(best_step)})
        for key, name in (("comm/bytes_up", "bytes_up"), ("comm/bytes_down", "bytes_down"),
                          ("time/round_s", "train_time_s"), ("time/eval_s", "eval_time_s")):
            values = h(key)
            if values:
                out[f"summary/{name}"] = float(sum(v for _, v in values))
        rounds = h("train/loss") or h("participation/sampled")
        if rounds:
            out["summary/rounds"] = float(len(rounds))
        clock = h("time/sim_clock_s")
        if clock:
            out["summary/sim_time_s"] = clock[-1][1]
        return out

    def log_final(self, metrics: Mapping[str, Any], models: Mapping[str, Mapping[str, np.ndarray]] | None = None) -> None:
        """After the last round: summary metrics, the per-client metrics table (CSV + JSON) of
        ``metrics`` (the last round's flat metrics) and each model as ``model/<name>.npz``
        (``global`` for the global model, ``client/<id>`` for personal models)."""
        step = int(metrics.get("round", 0))
        self.log_metrics(self.summary(), step=step)
        self.client.log_text(self.run_id, client_table_csv(metrics), CLIENT_TABLE)
        self.client.log_dict(self.run_id, client_metrics(metrics), CLIENT_TABLE.replace(".csv", ".json"))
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
            self.set_tags({"fedrsu.models": ",".join(names)})

    def finish(self, status: str = "FINISHED") -> None:
        self.client.set_terminated(self.run_id, status=status)
