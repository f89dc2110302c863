"""Reading an MLflow store: paged run searches, metric histories and logged artifacts.

The reading side of what ``actors.tracking`` writes, without importing ``actors`` (or Ray):
the names come from :mod:`fedrsu.common.tracking_schema`, the store is read with ``MlflowClient``.
"""
from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Iterable

import numpy as np
from mlflow.tracking import MlflowClient

from fedrsu.common import tracking_schema as S


def search_all(client: MlflowClient, exp_ids: list[str], filter_string: str, order_by: list[str] | None = None) -> Iterable:
    """Every run matching ``filter_string``, page by page."""
    token = None
    while True:
        page = client.search_runs(exp_ids, filter_string, max_results=1000, page_token=token, order_by=order_by)
        yield from page
        token = page.token
        if not token:
            return


def child_runs(client: MlflowClient, exp_id: str, parent_run_id: str, order_by: list[str] | None = None) -> list:
    """The runs nested under ``parent_run_id`` (a sweep's trial runs)."""
    return list(search_all(client, [exp_id], S.tag_filter(S.TAG_PARENT_RUN, parent_run_id), order_by))


def metric_history(client: MlflowClient, run_id: str, key: str) -> list[tuple[int, float]]:
    """``[(step, value)]`` of fedrsu metric ``key`` sorted by step, one value per step (the latest logged one),
    under its MLflow name (:func:`~fedrsu.common.tracking_schema.mlflow_metric_names`)."""
    for name in S.mlflow_metric_names(key):
        points = client.get_metric_history(run_id, name)
        if points:
            return S.latest_per_step((m.step, m.timestamp, m.value) for m in points)
    return []


def read_text_artifact(client: MlflowClient, run_id: str, path: str) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        return Path(client.download_artifacts(run_id, path, tmp)).read_text()


def client_table(client: MlflowClient, run_id: str) -> dict[str, dict[str, float]]:
    """The run's :data:`~fedrsu.common.tracking_schema.CLIENT_TABLE` as ``{id: {metric: value}}``."""
    return S.read_client_table(read_text_artifact(client, run_id, S.CLIENT_TABLE))


def client_failures(client: MlflowClient, run_id: str) -> dict[str, dict]:
    """The run's :data:`~fedrsu.common.tracking_schema.CLIENT_FAILURES_TABLE`: per client, rounds asked, failed, late,
    which rounds failed and the last reason."""
    return S.read_client_failures(read_text_artifact(client, run_id, S.CLIENT_FAILURES_TABLE))


def dropped_clients(client: MlflowClient, run_id: str) -> list[dict]:
    """The run's :data:`~fedrsu.common.tracking_schema.DROPPED_TABLE`: every (round, client) that did not arrive, and why."""
    return S.read_dropped_table(read_text_artifact(client, run_id, S.DROPPED_TABLE))


def run_error(run) -> str | None:
    """Why a trial run that did not finish failed (its ``fedrsu.error`` tag), or None; a run that failed
    without saying why reads "unknown error"."""
    if run.info.status == "FINISHED":
        return None
    error = run.data.tags.get(S.TAG_ERROR)
    return error if error else ("unknown error" if run.info.status == "FAILED" else None)


def logged_models(tags: dict[str, str]) -> list[str]:
    """The model names a trial run logged (``global``, ``client/<id>``), from its tags."""
    return S.parse_models_tag(tags.get(S.TAG_MODELS))


def load_pytorch_model(tracking_uri: str, run_id: str, name: str = S.GLOBAL_MODEL):
    """A logged model as its backbone module (``mlflow.pytorch.load_model`` of
    :func:`~fedrsu.common.tracking_schema.model_uri` of the run's tags; a global model logged as ``model`` by an
    older fedrsu too): ``model(pc1, pc2)[-1]`` is the predicted flow."""
    import mlflow
    import mlflow.pytorch

    from mlflow.exceptions import MlflowException

    tags = MlflowClient(tracking_uri).get_run(run_id).data.tags  # they name the global model
    prev = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(tracking_uri)  # runs:/ URIs resolve in the fluent store
    try:
        try:
            return mlflow.pytorch.load_model(S.model_uri(run_id, name, tags), map_location="cpu")
        except (MlflowException, OSError):
            if name != S.GLOBAL_MODEL:
                raise
            return mlflow.pytorch.load_model(S.model_uri(run_id, name), map_location="cpu")  # a run of an older fedrsu
    finally:
        mlflow.set_tracking_uri(prev)


def load_model(client: MlflowClient, run_id: str, name: str) -> dict[str, np.ndarray]:
    """The weights of a logged model (``model/<name>.npz``)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = client.download_artifacts(run_id, S.model_artifact(name), tmp)
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
