"""The MLflow UI's view of a sweep: its trial runs, with the columns a researcher compares, best first.

MLflow 3.18 has no documented way to set an experiment's default runs table. What it has is the shared view of
its UI's *Share* button: an experiment tag ``mlflow.sharedViewState.<key>`` that holds the page's search facets
(filter, sort) and table state (columns) as JSON, opened by the URL parameter ``viewStateShareKey=<key>``
(read from the UI's bundle, ``mlflow/server/js/build``: the key prefix, the JSON fallback and the field names;
pinned by ``tests/test_mlflow_models.py::test_the_sweeps_link_opens_its_trials_with_the_compared_columns``).
The same JSON carries the chart view's section order (``compareRunSections``; pinned by
``test_the_sweeps_chart_view_opens_on_seen_and_unseen``). The sweep writes one such view per grid and prints the link
that opens it. An MLflow that ignores the tag shows
its plain runs table, so nothing breaks; the tag is small and harmless to other clients.
"""
from __future__ import annotations

import json

from mlflow.tracking import MlflowClient

from fedrsu.common import tracking_schema as S

SHARED_VIEW_TAG_PREFIX = "mlflow.sharedViewState."  # MLflow's UI: the experiment tag of a shared view
# what a researcher compares (the paper's tables): the trial's setting (tags every trial run carries) and the
# headline metrics (seen and unseen clients, moving points, the personalised mean, the zero-flow reference)
SETTING_COLUMNS = (S.TAG_ALGORITHM, S.TAG_PARTICIPATION, S.TAG_BACKBONE, S.TAG_M, S.TAG_V, S.TAG_SEED)
METRIC_COLUMNS = ("seen/epe3d", "unseen/epe3d", "seen/accs", "seen/accr", "seen/epe3d_dyn", "unseen/accs",
                  "pfl/epe3d_mean", "zero_flow/seen/epe3d")


# the chart view's sections (a metric's section: its MLflow name without the last part), in reading order: the
# results, the zero-flow reference, training, the whole-run summary, then the run's workings (``zz/...``). Only
# sections every trial logs: the UI draws a listed section even when no run has its metrics; the others (each
# client's, val/seen, privacy, async, checkpoints, faults) come after these, in the order the UI meets them
CHART_SECTIONS = (S.SEEN, S.UNSEEN, S.PFL, f"{S.ZERO_FLOW}/{S.SEEN}", f"{S.ZERO_FLOW}/{S.UNSEEN}", S.TRAIN, S.SUMMARY,
                  *(f"{S.MLFLOW_DETAIL}/{family}" for family in (S.COMM, S.PARTICIPATION, S.TIME)))


def chart_sections() -> list[dict]:
    """The view's ``compareRunSections``: :data:`CHART_SECTIONS` in order (the UI keeps a shared view's order
    when ``isAccordionReordered`` is set; else it sorts sections by name)."""
    return [{"uuid": f"fedrsu-section-{i}", "name": name, "display": True, "isReordered": False}
            for i, name in enumerate(CHART_SECTIONS)]


def _column(kind: str, name: str) -> str:
    return f"{kind}.`{name}`"  # the UI's column id (and sort key) of a param, metric or tag


def runs_view(grid_name: str, axes: list[str], metric: str = "seen/epe3d", mode: str = "min") -> dict:
    """The view's JSON: the grid's trial runs (the parent sweep run filtered out, so no trial hides under a
    collapsed row), sorted by ``metric`` (best first), with the setting, the grid's own axes and the metrics; its
    chart view (``compareRunsMode=CHART``) opens on the results' sections (:data:`CHART_SECTIONS`)."""
    params = [a for a in axes if a not in ("fl.algorithm", "fl.participation", "model.backbone", "seed")]
    metric = S.mlflow_metric_name(metric)
    metrics = [metric] + [m for m in METRIC_COLUMNS if m != metric]
    columns = ([_column("tags", t) for t in SETTING_COLUMNS] + [_column("params", p) for p in params]
               + [_column("metrics", m) for m in metrics])
    return {"searchFilter": f"tags.`{S.TAG_KIND}` = '{S.KIND_TRIAL}' AND tags.`{S.TAG_GRID}` = '{grid_name}'",
            "orderByKey": _column("metrics", metric), "orderByAsc": mode == "min", "selectedColumns": columns,
            "compareRunSections": chart_sections(), "compareRunCharts": [], "isAccordionReordered": True}


def save_runs_view(tracking_uri: str, experiment_id: str, grid_name: str, axes: list[str],
                   metric: str = "seen/epe3d", mode: str = "min") -> str:
    """Write grid ``grid_name``'s view into its experiment; returns its share key
    (:func:`~fedrsu.common.tracking_schema.ui_view_key`)."""
    key = S.ui_view_key(grid_name)
    MlflowClient(tracking_uri).set_experiment_tag(
        experiment_id, SHARED_VIEW_TAG_PREFIX + key, json.dumps(runs_view(grid_name, axes, metric, mode)))
    return key
