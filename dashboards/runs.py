"""Load a sweep's trial runs from MLflow into plain records the tables and figures read.

A trial run is found by its tags (``fedrsu.kind = trial``, ``mlflow.parentRunId`` = the
sweep's parent run); its final values are the latest logged value of each metric (the
last round, which is always evaluated); its setting comes from its tags (algorithm,
backbone, participation fraction, M, V, seed) and its flattened config params.
"""
from __future__ import annotations

import ast
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import yaml
from mlflow.tracking import MlflowClient

from fedrsu.config import ExperimentConfig, config_from_dict
from fedrsu.evaluate import client_metrics

SWEEP_FILTER = "tags.`fedrsu.kind` = 'sweep'"


@dataclass
class TrialRecord:
    """One trial run: identity from tags and params, final metrics, status."""

    run_id: str
    name: str
    status: str
    experiment: str
    sweep_run_id: str
    tags: dict[str, str]
    params: dict[str, str]
    metrics: dict[str, float]
    start_time: int = 0

    @property
    def algorithm(self) -> str:
        return self.tags.get("algorithm") or self.params.get("fl.algorithm", "?")

    @property
    def backbone(self) -> str:
        return self.tags.get("backbone") or self.params.get("model.backbone", "?")

    @property
    def participation(self) -> float:
        return float(self.tags.get("participation_fraction") or self.params.get("fl.participation", "1"))

    @property
    def M(self) -> int:  # noqa: N802 - the paper's symbol
        return int(self.tags.get("M") or self.params.get("loss.multimodal_clients", "0"))

    @property
    def V(self) -> int:  # noqa: N802
        return int(self.tags.get("V") or self.params.get("data.vehicle_clients", "0"))

    @property
    def seed(self) -> int:
        return int(self.tags.get("seed") or self.params.get("seed", "0"))

    @property
    def preset(self) -> str:
        return self.tags.get("preset") or self.params.get("model.preset", "?")

    def hparams(self) -> tuple[tuple[str, str], ...]:
        """The algorithm's hyperparameters as logged (``fl.hparams.<name>`` params)."""
        return tuple(sorted((k[len("fl.hparams."):], v) for k, v in self.params.items() if k.startswith("fl.hparams.")))

    def param_list(self, key: str) -> list[str]:
        raw = self.params.get(key, "[]")
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            return [raw]
        return [str(v) for v in value] if isinstance(value, (list, tuple)) else [str(value)]

    def clients(self) -> dict[str, dict[str, float]]:
        """Final per-client metrics (``client/<id>/<metric>``) as ``{id: {metric: value}}``."""
        return client_metrics(self.metrics)

    def config_dict(self) -> dict[str, Any]:
        """The trial's config rebuilt from its flattened params (values parsed as Python literals)."""
        from fedrsu.configtools import set_dotted

        out: dict[str, Any] = {}
        for key, raw in self.params.items():
            try:
                value = ast.literal_eval(raw)
            except (ValueError, SyntaxError):
                value = raw
            set_dotted(out, key, value)
        return out


@dataclass
class Sweep:
    """The trial runs of one report section: one sweep (or all sweeps) of one experiment."""

    experiment: str
    title: str
    runs: list[TrialRecord]
    sweep_ids: list[str] = field(default_factory=list)
    tags: dict[str, str] = field(default_factory=dict)
    skipped: int = 0  # runs left out because they did not finish


def _pages(client: MlflowClient, exp_ids: list[str], filter_string: str, order_by: list[str] | None = None) -> Iterable:
    token = None
    while True:
        page = client.search_runs(exp_ids, filter_string, max_results=1000, page_token=token, order_by=order_by)
        yield from page
        token = page.token
        if not token:
            return


def _record(run, experiment: str) -> TrialRecord:
    return TrialRecord(run.info.run_id, run.info.run_name or run.info.run_id, run.info.status, experiment,
                       run.data.tags.get("mlflow.parentRunId", ""), dict(run.data.tags), dict(run.data.params),
                       dict(run.data.metrics), run.info.start_time or 0)


def trial_records(client: MlflowClient, exp_id: str, experiment: str, parent_run_id: str) -> list[TrialRecord]:
    runs = _pages(client, [exp_id], f"tags.`mlflow.parentRunId` = '{parent_run_id}'", ["attributes.start_time ASC"])
    return [_record(r, experiment) for r in runs]


def load_sweeps(tracking_uri: str, experiments: list[str], sweep: str = "latest", include_unfinished: bool = False) -> list[Sweep]:
    """One :class:`Sweep` per experiment: its latest sweep (``latest``), all its sweeps (``all``),
    or the sweep whose parent run id is given."""
    client = MlflowClient(tracking_uri)
    out = []
    for name in experiments:
        exp = client.get_experiment_by_name(name)
        if exp is None:
            known = ", ".join(e.name for e in client.search_experiments()) or "none"
            raise LookupError(f"no MLflow experiment '{name}' in {tracking_uri}; experiments: {known}")
        parents = list(_pages(client, [exp.experiment_id], SWEEP_FILTER, ["attributes.start_time DESC"]))
        if sweep not in ("latest", "all"):
            parents = [p for p in parents if p.info.run_id == sweep]
        elif sweep == "latest":
            parents = parents[:1]
        if not parents:
            raise LookupError(f"experiment '{name}' has no sweep {'' if sweep in ('latest', 'all') else sweep + ' '}(parent run) to report")
        runs = [r for p in parents for r in trial_records(client, exp.experiment_id, name, p.info.run_id)]
        kept = [r for r in runs if include_unfinished or r.status == "FINISHED"]
        tags = dict(parents[0].data.tags)
        title = tags.get("grid", name) if len(parents) == 1 else f"{name} ({len(parents)} sweeps)"
        out.append(Sweep(name, title, kept, [p.info.run_id for p in parents], tags, len(runs) - len(kept)))
    return out


def run_config(client: MlflowClient, run: TrialRecord) -> ExperimentConfig:
    """The trial's exact config (its ``config.yaml`` artifact; rebuilt from params if missing)."""
    with tempfile.TemporaryDirectory() as tmp:
        try:
            path = client.download_artifacts(run.run_id, "config.yaml", tmp)
        except Exception:  # noqa: BLE001 - no artifact (older run or other store): rebuild from the params
            return config_from_dict(run.config_dict())
        return config_from_dict(yaml.safe_load(Path(path).read_text()))
