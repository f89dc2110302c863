"""Links from the report back to its MLflow runs (the ``mlflow ui`` run page of each trial).

An ``http(s)`` tracking URI is an MLflow server, which serves the UI itself: its runs link to
``<uri>/#/experiments/<exp>/runs/<run>``. A SQLite or file store has no UI until someone runs
``mlflow ui --backend-store-uri <uri>`` (the sweep prints that command, on http://127.0.0.1:5000):
its runs link to the same path under ``--mlflow-ui-url`` (:data:`DEFAULT_UI_URL`).
"""
from __future__ import annotations

from urllib.parse import urlparse

from fedrsu.common.cli_errors import UsageError

from dashboards.runs import TrialRecord
from dashboards.table_model import Table

DEFAULT_UI_URL = "http://127.0.0.1:5000"
OPTION = "--mlflow-ui-url"


def ui_base(tracking_uri: str, mlflow_ui_url: str = DEFAULT_UI_URL) -> str:
    """The UI's root URL for ``tracking_uri``: the server itself, else ``mlflow_ui_url`` (checked: http(s)://HOST[:PORT])."""
    if urlparse(tracking_uri).scheme in ("http", "https"):
        return tracking_uri.rstrip("/")
    parsed = urlparse(mlflow_ui_url)
    if parsed.scheme not in ("http", "https") or not parsed.netloc:
        raise UsageError("not an http(s) URL of the MLflow UI", f"{OPTION} {mlflow_ui_url}",
                         f"give the address mlflow ui serves, e.g. {OPTION} {DEFAULT_UI_URL}")
    return mlflow_ui_url.rstrip("/")


def run_url(base: str, experiment_id: str, run_id: str) -> str:
    """The UI page of one run."""
    return f"{base}/#/experiments/{experiment_id}/runs/{run_id}"


def link_rows(table: Table, runs: dict[str, TrialRecord], base: str) -> None:
    """Give every row of ``table`` that summarises runs (``Table.row_runs``) a link to each of them: "MLflow run"
    for one, "seed N" for several (the run name where seeds repeat)."""
    for label, ids in table.row_runs.items():
        records = [runs[i] for i in ids if i in runs]
        seeds = [r.seed for r in records]
        distinct = len(set(seeds)) == len(seeds)
        table.links[label] = [("MLflow run" if len(records) == 1 else (f"seed {r.seed}" if distinct else r.name),
                               run_url(base, r.experiment_id, r.run_id)) for r in records]
