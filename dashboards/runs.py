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
from typing import Any

import yaml
from mlflow.tracking import MlflowClient

from fedrsu import tracking_schema as S
from fedrsu.config import ExperimentConfig, config_from_dict

from dashboards.store import child_runs, search_all

SWEEP_FILTER = S.tag_filter(S.TAG_KIND, S.KIND_SWEEP)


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

    def setting(self, tag: str, default: str) -> str:
        """A setting tag, else the config param it mirrors (``fedrsu.tracking_schema.TAG_PARAMS``)."""
        return self.tags.get(tag) or self.params.get(S.TAG_PARAMS[tag], default)

    @property
    def algorithm(self) -> str:
        return self.setting(S.TAG_ALGORITHM, "?")

    @property
    def backbone(self) -> str:
        return self.setting(S.TAG_BACKBONE, "?")

    @property
    def participation(self) -> float:
        return float(self.setting(S.TAG_PARTICIPATION_FRACTION, "1"))

    @property
    def M(self) -> int:  # noqa: N802 - the paper's symbol
        return int(self.setting(S.TAG_M, "0"))

    @property
    def V(self) -> int:  # noqa: N802
        return int(self.setting(S.TAG_V, "0"))

    @property
    def seed(self) -> int:
        return int(self.setting(S.TAG_SEED, "0"))

    @property
    def preset(self) -> str:
        return self.setting(S.TAG_PRESET, "?")

    def hparams(self) -> tuple[tuple[str, str], ...]:
        """The algorithm's hyperparameters as logged (``fl.hparams.<name>`` params)."""
        prefix = S.PARAM_HPARAMS_PREFIX
        return tuple(sorted((k[len(prefix):], v) for k, v in self.params.items() if k.startswith(prefix)))

    def models(self) -> list[str]:
        """The final models the trial logged (``global``, ``client/<id>``)."""
        return S.parse_models_tag(self.tags.get(S.TAG_MODELS))

    def param_list(self, key: str) -> list[str]:
        raw = self.params.get(key, "[]")
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            return [raw]
        return [str(v) for v in value] if isinstance(value, (list, tuple)) else [str(value)]

    def clients(self) -> dict[str, dict[str, float]]:
        """Final per-client metrics (``client/<id>/<metric>``) as ``{id: {metric: value}}``."""
        return S.client_metrics(self.metrics)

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


def _record(run, experiment: str) -> TrialRecord:
    return TrialRecord(run.info.run_id, run.info.run_name or run.info.run_id, run.info.status, experiment,
                       run.data.tags.get(S.TAG_PARENT_RUN, ""), dict(run.data.tags), dict(run.data.params),
                       dict(run.data.metrics), run.info.start_time or 0)


def trial_records(client: MlflowClient, exp_id: str, experiment: str, parent_run_id: str) -> list[TrialRecord]:
    runs = child_runs(client, exp_id, parent_run_id, ["attributes.start_time ASC"])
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
        parents = list(search_all(client, [exp.experiment_id], SWEEP_FILTER, ["attributes.start_time DESC"]))
        if sweep not in ("latest", "all"):
            parents = [p for p in parents if p.info.run_id == sweep]
        elif sweep == "latest":
            parents = parents[:1]
        if not parents:
            raise LookupError(f"experiment '{name}' has no sweep {'' if sweep in ('latest', 'all') else sweep + ' '}(parent run) to report")
        runs = [r for p in parents for r in trial_records(client, exp.experiment_id, name, p.info.run_id)]
        kept = [r for r in runs if include_unfinished or r.status == "FINISHED"]
        tags = dict(parents[0].data.tags)
        title = tags.get(S.TAG_GRID, name) if len(parents) == 1 else f"{name} ({len(parents)} sweeps)"
        out.append(Sweep(name, title, kept, [p.info.run_id for p in parents], tags, len(runs) - len(kept)))
    return out


def run_config(client: MlflowClient, run: TrialRecord) -> ExperimentConfig:
    """The trial's exact config (its ``config.yaml`` artifact; rebuilt from params if missing)."""
    with tempfile.TemporaryDirectory() as tmp:
        try:
            path = client.download_artifacts(run.run_id, S.CONFIG_ARTIFACT, tmp)
        except Exception:  # noqa: BLE001 - no artifact (older run or other store): rebuild from the params
            return config_from_dict(run.config_dict())
        return config_from_dict(yaml.safe_load(Path(path).read_text()))
