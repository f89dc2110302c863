"""Load a sweep's trial runs from MLflow into plain records the tables and figures read.

A trial run is found by its tags (``fedrsu.kind = trial``, ``mlflow.parentRunId`` = the
sweep's parent run); its final values are the latest logged value of each metric (the
last round, which is always evaluated); its setting comes from its tags (algorithm,
backbone, participation fraction, M, V, seed) and its flattened config params.
"""
from __future__ import annotations

import ast
import sqlite3
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mlflow.tracking import MlflowClient

from fedrsu.common import tracking_schema as S
from fedrsu.config import ExperimentConfig, config_from_dict
from fedrsu.common.tracking_store import READ_FIX
from fedrsu.common.yaml_files import load_yaml_text

from dashboards.store import child_runs, search_all

SWEEP_FILTER = S.tag_filter(S.TAG_KIND, S.KIND_SWEEP)


def store_error_message(exc: BaseException, uri: str) -> str | None:
    """One line for an error the MLflow store raised while being read (a corrupt or foreign store, a
    server that went away), or None for any other error."""
    from mlflow.exceptions import MlflowException

    where = f"--tracking-uri {uri}"
    seen: set[int] = set()
    cause: BaseException | None = exc
    while cause is not None and id(cause) not in seen:
        seen.add(id(cause))
        if isinstance(cause, sqlite3.DatabaseError) or type(cause).__module__.startswith("sqlalchemy"):
            return f"the MLflow store cannot be read ({str(cause).splitlines()[0] if str(cause) else type(cause).__name__}), {where} ({READ_FIX})"
        cause = cause.__cause__ or cause.__context__
    if isinstance(exc, MlflowException):
        text = str(exc.message if hasattr(exc, "message") else exc).strip().splitlines()
        return f"the MLflow store refused the request ({text[0] if text else exc.error_code}), {where} ({READ_FIX})"
    return None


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
    experiment_id: str = ""

    def setting(self, tag: str, default: str) -> str:
        """A setting tag, else the config param it mirrors (``fedrsu.common.tracking_schema.TAG_PARAMS``)."""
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
        """The model preset (``model.preset``)."""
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
        from fedrsu.common.configtools import set_dotted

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
    selection: str = ""  # which sweep(s) it shows (parent run id, name, start time) and which it passed over
    skipped_sweeps: int = 0  # sweeps passed over because they never started a trial

    @property
    def scale_preset(self) -> str:
        """The sweep's scale preset (its parent run's ``scale_preset`` tag; parent runs of an older fedrsu
        named it ``preset``, which on trial runs is the model preset)."""
        return self.tags.get(S.TAG_SCALE_PRESET) or self.tags.get(S.TAG_PRESET) or "?"


def _record(run, experiment: str) -> TrialRecord:
    return TrialRecord(run.info.run_id, run.info.run_name or run.info.run_id, run.info.status, experiment,
                       run.data.tags.get(S.TAG_PARENT_RUN, ""), dict(run.data.tags), dict(run.data.params),
                       S.metric_keys(run.data.metrics), run.info.start_time or 0, run.info.experiment_id)


def trial_records(client: MlflowClient, exp_id: str, experiment: str, parent_run_id: str) -> list[TrialRecord]:
    runs = child_runs(client, exp_id, parent_run_id, ["attributes.start_time ASC"])
    return [_record(r, experiment) for r in runs]


def started_a_round(run: TrialRecord) -> bool:
    """Whether the trial logged at least one round (its round index or a per-round counter)."""
    return any(k in run.metrics for k in (S.ROUND, *S.ROUND_COUNTERS))


def describe_sweep(parent) -> str:
    """``sweep <id> (<name>, started <YYYY-mm-dd HH:MM:SS>)`` of a parent run."""
    started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime((parent.info.start_time or 0) / 1000))
    return f"sweep {parent.info.run_id} ({parent.info.run_name or '?'}, started {started})"


def load_sweeps(tracking_uri: str, experiments: list[str], sweep: str = "latest", include_unfinished: bool = False) -> list[Sweep]:
    """One :class:`Sweep` per experiment: its latest sweep (``latest``), all its sweeps (``all``),
    or the sweep whose parent run id is given. ``latest`` and ``all`` pass over sweeps that never
    started a trial (no trial runs, or none that logged a round: a sweep that failed at start-up);
    :attr:`Sweep.selection` says which sweep is shown and how many were passed over."""
    client = MlflowClient(tracking_uri)
    out = []
    for name in experiments:
        exp = client.get_experiment_by_name(name)
        if exp is None:
            known = ", ".join(e.name for e in client.search_experiments()) or "none"
            raise LookupError(f"no MLflow experiment '{name}', --tracking-uri {tracking_uri} "
                              f"(give one of its experiments: {known})")
        parents = list(search_all(client, [exp.experiment_id], SWEEP_FILTER, ["attributes.start_time DESC"]))
        if sweep not in ("latest", "all"):
            chosen = [p for p in parents if p.info.run_id == sweep]
            if not chosen:
                raise LookupError(f"experiment '{name}' has no sweep (parent run) {sweep}, --sweep {sweep} "
                                  f"(give latest, all or one of: {', '.join(p.info.run_id for p in parents) or 'none'})")
            picked = [(chosen[0], trial_records(client, exp.experiment_id, name, sweep))]
            empty = []
        else:
            picked, empty = [], []
            for p in parents:
                runs = trial_records(client, exp.experiment_id, name, p.info.run_id)
                (picked if any(started_a_round(r) for r in runs) else empty).append((p, runs))
                if sweep == "latest" and picked:
                    break
            if not picked:
                if not parents:
                    raise LookupError(f"experiment '{name}' has no sweep (parent run) to report, --tracking-uri "
                                      f"{tracking_uri} (run a sweep into this experiment first)")
                raise LookupError(f"experiment '{name}' has no sweep that started a trial ({len(parents)} sweep(s) "
                                  f"without a logged round, the latest {describe_sweep(parents[0])}), --tracking-uri "
                                  f"{tracking_uri} (rerun the sweep, or pass --sweep RUN_ID to report one anyway)")
        runs = [r for _, rs in picked for r in rs]
        kept = [r for r in runs if include_unfinished or r.status == "FINISHED"]
        tags = dict(picked[0][0].data.tags)
        title = tags.get(S.TAG_GRID, name) if len(picked) == 1 else f"{name} ({len(picked)} sweeps)"
        selection = (f"showing {describe_sweep(picked[0][0])}" if len(picked) == 1 else
                     f"pooling {len(picked)} sweeps: " + ", ".join(describe_sweep(p) for p, _ in picked))
        selection += f" of experiment '{name}'"
        if empty:
            n = len(empty)
            selection += f"; skipped {n} {'later ' if sweep == 'latest' else ''}sweep{'s' if n > 1 else ''} with no trials"
        out.append(Sweep(name, title, kept, [p.info.run_id for p, _ in picked], tags, len(runs) - len(kept), selection,
                         len(empty)))
    return out


def run_config(client: MlflowClient, run: TrialRecord) -> ExperimentConfig:
    """The trial's exact config (its ``config.yaml`` artifact; rebuilt from params if missing)."""
    with tempfile.TemporaryDirectory() as tmp:
        try:
            path = client.download_artifacts(run.run_id, S.CONFIG_ARTIFACT, tmp)
        except Exception:  # noqa: BLE001 - no artifact (older run or other store): rebuild from the params
            return config_from_dict(run.config_dict())
        return config_from_dict(load_yaml_text(Path(path).read_text(), f"{S.CONFIG_ARTIFACT} of run {run.run_id}"))
