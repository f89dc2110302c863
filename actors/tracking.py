"""MLflow tracking: one parent run per sweep, one child run per trial.

The driver creates the store, the experiment and the parent run once (a fresh SQLite
store must not be initialised by several processes at once); trials then write their own
child run through ``MlflowClient`` with an explicit tracking URI, batching every call.

A trial's child run survives interruption: a restored trial passes the run id it kept in
its checkpoint (or found by its trial-id tag, ``actors.trial``), so ``--resume`` never
creates a second run per trial. Metric steps re-logged after a restore are resolved by
:func:`metric_history` (latest value per step wins). Metric keys, tags and artifact paths are
those of :mod:`fedrsu.common.tracking_schema`; reading runs back is ``dashboards.store``'s job.

What MLflow itself understands is written too: every run carries the code that wrote it
(``mlflow.source.name``, and ``mlflow.source.git.commit`` / ``.branch`` / ``.dirty`` when the code is a
git checkout); the experiment is a model-training one (``mlflow.experimentKind``), so the UI opens on
its runs; a trial's final model(s) are MLflow models that serve (the backbone module, pickled, under the
``pytorch`` flavour and a pyfunc flow predictor, with a signature and an input example; :func:`log_pytorch_models`,
:mod:`actors.flow_model`) next to the raw ``model/<name>.npz`` weights, the global one optionally registered
(:func:`register_model`); its client shards are dataset inputs with a digest (:func:`shard_datasets`); after the sweep
the parent run gets the comparison table, summary metrics and the report (:func:`log_sweep_results`).
"""
from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np
from mlflow.entities import Dataset, DatasetInput, InputTag, Metric, Param, RunTag
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from fedrsu.common import tracking_schema as S
from fedrsu.common.configtools import flatten
from fedrsu.common.tracking_schema import client_metrics, client_table_csv, model_artifact
from dashboards.store import metric_history, search_all
from fedrsu.common.tracking_store import sqlite_path, store_lock

from actors.flow_model import INPUTS, OUTPUT

MAX_PARAM_LEN = 6000
PROJECT_ROOT = Path(__file__).resolve().parents[1]  # the checkout this code runs from


@functools.lru_cache(maxsize=None)
def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(PROJECT_ROOT), *args], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def source_tags() -> dict[str, str]:
    """MLflow's source tags of the code running now: its entry point, and its git commit, branch and
    whether tracked files differ from the commit (only when this code is a git checkout: a Ray job's
    uploaded working dir is not, and gets the entry point alone)."""
    tags = {S.TAG_SOURCE_NAME: S.SOURCE_NAME, S.TAG_SOURCE_TYPE: S.SOURCE_TYPE}
    commit = _git("rev-parse", "HEAD")
    if commit:
        tags[S.TAG_GIT_COMMIT] = commit
        branch = _git("rev-parse", "--abbrev-ref", "HEAD")
        if branch and branch != "HEAD":
            tags[S.TAG_GIT_BRANCH] = branch
        status = _git("status", "--porcelain", "--untracked-files=no")
        if status is not None:
            tags[S.TAG_GIT_DIRTY] = str(bool(status)).lower()
    return tags


def is_local_store(tracking_uri: str) -> bool:
    """SQLite or file stores write artifacts straight to a path; servers proxy them."""
    return tracking_uri.startswith(("sqlite:", "file:")) or "://" not in tracking_uri


def ensure_store(tracking_uri: str) -> None:
    """Create a SQLite store's schema once: MLflow creates its tables on first use, and two sweeps
    doing that at once on a new file collide ("table ... already exists"), so the first use holds
    the exclusive :func:`~fedrsu.common.tracking_store.store_lock`; the second waits, then finds
    the tables. Other stores need nothing (a server creates its own schema)."""
    db = sqlite_path(tracking_uri)
    if db is None:
        return
    with store_lock(db, tracking_uri, exclusive=True):
        MlflowClient(tracking_uri).search_experiments(max_results=1)


def prepare_experiment(tracking_uri: str, name: str, artifact_root: str | Path | None = None) -> str:
    """Create (or find) the experiment; returns its id. Creates the store's schema once
    (:func:`ensure_store`); another sweep creating the same experiment meanwhile is no error.

    ``artifact_root`` applies to local stores only; an ``mlflow server`` chooses (and serves)
    the artifact location itself, so trials on other nodes can upload through it.
    """
    ensure_store(tracking_uri)
    client = MlflowClient(tracking_uri)
    kind = {S.TAG_EXPERIMENT_KIND: S.EXPERIMENT_KIND_TRAINING}
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        if S.TAG_EXPERIMENT_KIND not in exp.tags:  # an experiment of an older fedrsu (or made elsewhere)
            client.set_experiment_tag(exp.experiment_id, S.TAG_EXPERIMENT_KIND, S.EXPERIMENT_KIND_TRAINING)
        return exp.experiment_id
    location = Path(artifact_root).resolve().as_uri() if artifact_root and is_local_store(tracking_uri) else None
    try:
        return client.create_experiment(name, artifact_location=location, tags=kind)
    except MlflowException as exc:
        exp = client.get_experiment_by_name(name) if exc.error_code == "RESOURCE_ALREADY_EXISTS" else None
        if exp is None:
            raise
        return exp.experiment_id  # another sweep created it since we looked


def parent_tags(tags: Mapping[str, str]) -> dict[str, str]:
    """A parent run's tags: the scale preset under :data:`~fedrsu.common.tracking_schema.TAG_SCALE_PRESET` (a caller's
    ``preset`` is the scale preset here; on trial runs ``preset`` is the model preset), the kind and the source."""
    out = dict(tags)
    if S.TAG_PRESET in out:
        out.setdefault(S.TAG_SCALE_PRESET, out.pop(S.TAG_PRESET))
    return {**source_tags(), **out, S.TAG_KIND: S.KIND_SWEEP}


def start_parent_run(tracking_uri: str, experiment_id: str, run_name: str, tags: Mapping[str, str], params: Mapping[str, Any]) -> str:
    client = MlflowClient(tracking_uri)
    run = client.create_run(experiment_id, run_name=run_name, tags=parent_tags(tags))
    log_params(client, run.info.run_id, params)
    return run.info.run_id


def reopen_parent_run(tracking_uri: str, run_id: str) -> int:
    """Mark a resumed sweep's parent run RUNNING again; returns how often it was resumed. A parent run of an
    older fedrsu gets its scale preset under its own tag name."""
    client = MlflowClient(tracking_uri)
    run = client.get_run(run_id)
    resumes = int(run.data.tags.get(S.TAG_RESUMES, "0")) + 1
    client.update_run(run_id, status="RUNNING")
    client.set_tag(run_id, S.TAG_RESUMES, str(resumes))
    if S.TAG_PRESET in run.data.tags and S.TAG_SCALE_PRESET not in run.data.tags:
        client.set_tag(run_id, S.TAG_SCALE_PRESET, run.data.tags[S.TAG_PRESET])
        client.delete_tag(run_id, S.TAG_PRESET)
    return resumes


def close_parent_run(tracking_uri: str, run_id: str, status: str) -> list[str]:
    """End a sweep's parent run with ``status``; an interrupted one (``KILLED``) first ends every child run still
    RUNNING: Tune may end a trial's process before its teardown closed the run (a loaded machine). Those end KILLED
    (end time now; a resume reopens them), or FINISHED when a scheduler had stopped them (tagged
    ``fedrsu.stopped_early``, as :meth:`TrialRun.finish` does); FINISHED and FAILED children are left as they are.
    Returns the ids of the children it ended."""
    client = MlflowClient(tracking_uri)
    ended: list[str] = []
    try:
        if status == "KILLED":
            for child in running_children(client, run_id):
                client.set_terminated(child.info.run_id,
                                      status="FINISHED" if S.TAG_STOPPED_EARLY in child.data.tags else "KILLED")
                ended.append(child.info.run_id)
    finally:
        client.set_terminated(run_id, status=status)
    return ended


def running_children(client: MlflowClient, parent_run_id: str) -> list:
    """The child runs of ``parent_run_id`` whose status is RUNNING (every page of the search)."""
    experiment_id = client.get_run(parent_run_id).info.experiment_id
    query = f"{S.tag_filter(S.TAG_PARENT_RUN, parent_run_id)} and attributes.status = 'RUNNING'"
    return list(search_all(client, [experiment_id], query))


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
        self.resumed = run_id is not None
        if run_id is None:
            run = self.client.create_run(experiment_id, run_name=run_name,
                                         tags={**source_tags(), **tags, S.TAG_PARENT_RUN: parent_run_id,
                                               S.TAG_KIND: S.KIND_TRIAL})
            run_id = run.info.run_id
            log_params(self.client, run_id, params)
        else:  # a restarted attempt: RUNNING again; the last attempt's error (or pause) no longer stands
            self.client.update_run(run_id, status="RUNNING")
            stale = self.client.get_run(run_id).data.tags.keys() & {S.TAG_ERROR, S.TAG_ERROR_DETERMINISTIC,
                                                                    S.TAG_STOPPED_EARLY}
            for key in sorted(stale):
                self.client.delete_tag(run_id, key)
        self.run_id = run_id
        self.tracking_uri = tracking_uri
        self.experiment_id = experiment_id

    def log_metrics(self, metrics: Mapping[str, Any], step: int) -> None:
        ts = int(time.time() * 1000)
        items = [Metric(S.mlflow_metric_name(k), v, ts, step) for k, v in numeric_metrics(metrics).items()]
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

    def log_final(self, metrics: Mapping[str, Any], models: Mapping[str, Mapping[str, np.ndarray]] | None = None,
                  model_config: Any = None, input_example: Mapping[str, np.ndarray] | None = None,
                  register_as: str | None = None) -> dict[str, str]:
        """After the last round: summary metrics, the per-client metrics table (CSV + JSON) of
        ``metrics`` (the last round's flat metrics) and each model as ``model/<name>.npz``
        (``global`` for the global model, ``client/<id>`` for personal models); with ``model_config``
        (the trial's ``ModelConfig``) each one also as an MLflow model (:func:`log_pytorch_models`), and with
        ``register_as`` the global one as a new version of that registered model (:func:`register_model`).
        Returns ``{name: logged model id}``."""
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
        if model_config is None or not names:
            return {}
        tags = self.client.get_run(self.run_id).data.tags
        ids = log_pytorch_models(self.tracking_uri, self.experiment_id, self.run_id, model_config,
                                 {n: models[n] for n in names}, input_example, step=step, run_tags=tags)
        if register_as and S.GLOBAL_MODEL in ids:
            try:
                register_model(self.tracking_uri, register_as, ids[S.GLOBAL_MODEL], self.run_id, tags)
            except Exception as exc:  # noqa: BLE001 - the trained, logged run stands; the run says what is missing
                reason = f"{register_as}: {type(exc).__name__}: {' '.join(str(exc).split())}"
                self.set_tags({S.TAG_REGISTER_ERROR: reason[: S.MAX_TAG_LEN]})
                print(f"fedrsu: could not register the global model of run {self.run_id} as {reason}", file=sys.stderr)
        return ids

    def has_inputs(self) -> bool:
        run = self.client.get_run(self.run_id)
        return bool(run.inputs and run.inputs.dataset_inputs)

    def log_datasets(self, datasets: list[tuple[Dataset, str]]) -> None:
        """Dataset inputs, each with its context (``train``/``test``) as :data:`~fedrsu.common.tracking_schema.TAG_DATASET_CONTEXT`."""
        if datasets:
            self.client.log_inputs(self.run_id, [DatasetInput(d, [InputTag(S.TAG_DATASET_CONTEXT, ctx)]) for d, ctx in datasets])

    def log_tables(self, tables: Mapping[str, str]) -> None:
        """Text artifacts by path (the client-failure and dropped-client tables; overwritten each round)."""
        for path, text in tables.items():
            self.client.log_text(self.run_id, text, path)

    def record_error(self, reason: str, deterministic: bool) -> None:
        """Why the trial failed (:data:`~fedrsu.common.tracking_schema.TAG_ERROR`) and whether a retry would repeat it."""
        self.set_tags({S.TAG_ERROR: reason[: S.MAX_TAG_LEN], S.TAG_ERROR_DETERMINISTIC: str(deterministic).lower()})

    def stopped_early(self) -> bool:
        """A scheduler stopped this trial (``fedrsu.stopped_early``, set by the trial or the driver's callback)."""
        return S.TAG_STOPPED_EARLY in self.client.get_run(self.run_id).data.tags

    def finish(self, status: str = "FINISHED") -> None:
        """End the run; a run a scheduler stopped ends FINISHED whatever its process met while Tune tore it down
        (its server's actors go with the trial's placement group, so its last call may fail)."""
        if status != "FINISHED" and self.stopped_early():
            status = "FINISHED"
        self.client.set_terminated(self.run_id, status=status)


# --------------------------------------------------------------------------- MLflow models of the backbones
@contextlib.contextmanager
def _fluent_store(tracking_uri: str, experiment_id: str | None = None) -> Iterator[None]:
    """``Model.log`` and ``mlflow.register_model`` write through the fluent API: this store (and experiment: a logged
    model's experiment is the fluent one, not its run's) while they run, and MLflow's pickle advice quiet (the module
    is pickled on purpose: the backbones take two clouds and return a list, which 'pt2' export cannot express)."""
    import mlflow

    prev_uri = mlflow.get_tracking_uri()
    quiet = logging.getLogger("mlflow.pytorch")
    level = quiet.level
    mlflow.set_tracking_uri(tracking_uri)
    if experiment_id is not None:
        mlflow.set_experiment(experiment_id=experiment_id)
    quiet.setLevel(logging.ERROR)
    try:
        yield
    finally:
        quiet.setLevel(level)
        mlflow.set_tracking_uri(prev_uri)


def example_pair(n_points: int, pair: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """The input example of a logged model: ``{"pc1", "pc2"}``, each (N, 3) float32 (a sampled, centred pair when one
    is given, else a deterministic random one): what its pyfunc flavour predicts on
    (:class:`actors.flow_model.FlowPredictor`)."""
    if pair is None:
        rng = np.random.default_rng(0)
        pc1 = rng.uniform(-20, 20, (n_points, 3)).astype(np.float32)
        pair = {"pc1": pc1, "pc2": pc1 + np.array([0.5, 0.0, 0.0], np.float32)}
    return {k: np.ascontiguousarray(pair[k], np.float32) for k in INPUTS}


def shard_example(data_cfg: Any) -> dict[str, np.ndarray]:
    """:func:`example_pair` of the run's first test pair on this node, sampled as the clients sample it
    (:func:`fedrsu.data.training.manifest.example_pair`); a random pair when no test shard is here."""
    from fedrsu.data.training.manifest import example_pair as data_example

    return example_pair(data_cfg.num_points, data_example(data_cfg))


def _signature():
    """Named float32 tensors ``pc1``, ``pc2`` of shape (-1, 3) -> ``flow`` (-1, 3): a dict of two (N, 3) arrays passes
    pyfunc's schema enforcement (``mlflow.models.utils._enforce_tensor_schema``), and so does the JSON
    ``{"inputs": {"pc1": [[x, y, z], ...], "pc2": [...]}}`` of ``mlflow models predict`` / ``serve``."""
    from mlflow.models.signature import ModelSignature
    from mlflow.types.schema import Schema, TensorSpec

    spec = lambda name: TensorSpec(np.dtype(np.float32), (-1, 3), name)  # noqa: E731
    return ModelSignature(inputs=Schema([spec(k) for k in INPUTS]), outputs=Schema([spec(OUTPUT)]))


def build_module(model_config: Any, params: Mapping[str, np.ndarray]):
    """The trial's backbone (``fedrsu.sceneflow.backbones``) with ``params`` loaded, in eval mode, on the CPU."""
    from fedrsu.sceneflow.backbones import build_backbone
    from fedrsu.common.params import set_params

    module = build_backbone(model_config.backbone, model_config.preset, **dict(model_config.options or {}))
    set_params(module, params)
    return module.eval()


def log_pytorch_models(tracking_uri: str, experiment_id: str, run_id: str, model_config: Any,
                       models: Mapping[str, Mapping[str, np.ndarray]], input_example: Mapping[str, np.ndarray] | None = None,
                       step: int = 0, run_tags: Mapping[str, str] | None = None) -> dict[str, str]:
    """Each of ``models`` (``global`` / ``client/<id>`` -> weights) as an MLflow model of the run (:mod:`actors.flow_model`:
    the backbone module under the ``pytorch`` flavour, a flow predictor under ``python_function``), named
    :func:`~fedrsu.common.tracking_schema.mlflow_model_name` of the run's tags (``<grid>-<algorithm>-<backbone>``,
    ``client-<id>``) and tagged with its fedrsu name, client and source. ``mlflow.pyfunc.load_model(uri).predict(
    {"pc1": (N, 3), "pc2": (N, 3)})`` -> the (N, 3) flow; ``mlflow.pytorch.load_model(uri)`` -> the backbone, called as
    ``model(pc1, pc2)[-1]``. Input example: ``input_example`` (or :func:`example_pair`), checked by MLflow's serving
    validation as it is logged. Returns ``{name: model id}``."""
    import mlflow
    import torch
    from mlflow.models import Model

    from actors import flow_model

    example = dict(input_example) if input_example is not None else example_pair(256)
    requirements = [f"torch=={torch.__version__.split('+')[0]}", f"numpy=={np.__version__}", f"mlflow=={mlflow.__version__}"]
    metadata = {"backbone": model_config.backbone, "preset": model_config.preset,
                "options": json.dumps(dict(model_config.options or {}), sort_keys=True, default=str),
                "predict": "pyfunc: {pc1: (N, 3), pc2: (M, 3)} float32 -> flow (N, 3) float32 (clouds centred on pc1's "
                           "centroid first); pytorch: model(pc1, pc2) on (B, N, 3) centred clouds -> list of (B, N, 3) "
                           "flows, the last one the prediction",
                "requires": "the fedrsu package (the pickled backbone's classes and actors.flow_model)"}
    ids = {}
    with _fluent_store(tracking_uri, experiment_id):
        for name, params in models.items():
            tags = {**source_tags(), S.TAG_MODEL: name}
            if name != S.GLOBAL_MODEL:
                tags[S.TAG_MODEL_CLIENT] = name.split("/", 1)[1]
            info = Model.log(artifact_path=None, name=S.mlflow_model_name(name, run_tags), flavor=flow_model,
                             flavor_name="pytorch", run_id=run_id, tags=tags, step=step, metadata=metadata,
                             pytorch_model=build_module(model_config, params), signature=_signature(),
                             input_example=example, serialization_format="pickle", pip_requirements=requirements)
            ids[name] = info.model_id
    return ids


def register_model(tracking_uri: str, registered_name: str, model_id: str, run_id: str,
                   run_tags: Mapping[str, str]) -> int:
    """A new version of the registered model ``registered_name`` (created when missing) from the logged model
    ``model_id``, tagged with :data:`~fedrsu.common.tracking_schema.VERSION_TAGS` of the run and its id; a run that
    already registered that logged model (a retried finish) gets no second version. Returns the version."""
    import mlflow
    from mlflow.exceptions import MlflowException

    client = MlflowClient(tracking_uri)
    try:
        for version in client.search_model_versions(f"name = '{registered_name}' and run_id = '{run_id}'"):
            if version.source == f"models:/{model_id}":
                return int(version.version)
    except MlflowException:  # no such registered model yet
        pass
    tags = {**{k: run_tags[k] for k in S.VERSION_TAGS if k in run_tags}, S.TAG_VERSION_RUN_ID: run_id}
    with _fluent_store(tracking_uri):
        version = mlflow.register_model(f"models:/{model_id}", registered_name, tags=tags)
    return int(version.version)


# --------------------------------------------------------------------------- dataset inputs
def shard_datasets(data_cfg: Any) -> list[tuple[Dataset, str]]:
    """The trial's shard manifest (:func:`fedrsu.data.training.manifest.shard_manifest`) as MLflow datasets:
    name ``<client>/<split>``, source the shard's path, the entry's digest, each with its context (the split).
    Nothing is uploaded. A population of virtual RSUs is one dataset, ``population``, named by its recipe."""
    from fedrsu.data.training.manifest import shard_manifest

    manifest = shard_manifest(data_cfg)
    if manifest.population is not None:
        recipe = manifest.population
        return [(Dataset(S.dataset_name("population", "all"), manifest.population_digest(), S.DATASET_SOURCE_TYPE,
                         json.dumps({"recipe": recipe}, default=str), profile=json.dumps(recipe, default=str)), "train")]
    out = []
    for e in manifest.entries:
        profile: dict[str, Any] = {"client": e.client, "split": e.split, **e.recipe}
        if e.present:
            profile["bytes"] = e.path.stat().st_size
        source = json.dumps({"uri": e.path.as_uri()})
        out.append((Dataset(S.dataset_name(e.client, e.split), e.digest(), S.DATASET_SOURCE_TYPE, source,
                            profile=json.dumps(profile)), e.split))
    return out


def log_sweep_results(tracking_uri: str, parent_run_id: str, table: str, summary: Mapping[str, Any],
                      report_dir: str | Path | None = None) -> dict[str, float]:
    """The parent run's record of a finished (or stopped) sweep: the comparison table
    (:data:`~fedrsu.common.tracking_schema.COMPARISON_TABLE`), the summary as JSON and as ``sweep/*`` metrics (trials,
    finished, failed, wall time, best final seen epe3d of the finished trials) and the report directory under
    :data:`~fedrsu.common.tracking_schema.REPORT_DIR`. Returns the metrics."""
    client = MlflowClient(tracking_uri)
    parent = client.get_run(parent_run_id)
    children = client.search_runs([parent.info.experiment_id], S.tag_filter(S.TAG_PARENT_RUN, parent_run_id), max_results=5000)
    finished = [c for c in children if c.info.status == "FINISHED"]
    metrics = {S.SWEEP_TRIALS: float(summary.get("num_trials", len(children))), S.SWEEP_FINISHED: float(len(finished)),
               S.SWEEP_FAILED: float(sum(c.info.status == "FAILED" for c in children))}
    if summary.get("wall_s") is not None:
        metrics[S.SWEEP_WALL_S] = float(summary["wall_s"])
    best = [c.data.metrics[S.SEEN_EPE3D] for c in finished if S.SEEN_EPE3D in c.data.metrics]
    if best:
        metrics[S.SWEEP_BEST_SEEN_EPE3D] = float(min(best))
    ts = int(time.time() * 1000)
    client.log_batch(parent_run_id, metrics=[Metric(k, v, ts, 0) for k, v in metrics.items()], synchronous=True)
    client.log_text(parent_run_id, table, S.COMPARISON_TABLE)
    client.log_dict(parent_run_id, {**dict(summary), "metrics": metrics}, S.SWEEP_SUMMARY)
    if report_dir is not None and Path(report_dir).is_dir():
        client.log_artifacts(parent_run_id, str(report_dir), S.REPORT_DIR)
    return metrics
