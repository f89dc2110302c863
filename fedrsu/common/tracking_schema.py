"""The MLflow tracking schema: every metric key, tag, param prefix and artifact path of a run.

One home for the names: the core builds a round's flat metrics with it (``fedrsu.fl.round``,
``fedrsu.fl.evaluate``), ``actors/`` writes runs with it and ``dashboards/`` reads them with it.
Pure (standard library only), so every layer may import it. Client ids contain ``/``
(``dair_v2x/yizhuang02``); metric names never do, which is how keys are parsed back.
"""
from __future__ import annotations

import csv
import io
import re
from pathlib import Path
from typing import Any, Iterable, Mapping

# --------------------------------------------------------------------------- metrics
ROUND = "round"  # the round index in a round's flat metrics (also its MLflow step)

TRAIN, SEEN, UNSEEN, CLIENT, PFL = "train", "seen", "unseen", "client", "pfl"
PARTICIPATION, COMM, TIME, FAULT, SUMMARY = "participation", "comm", "time", "fault", "summary"
EVAL_SCOPES = (SEEN, UNSEEN)  # the global model on the seen / unseen clients' union
METRIC_NAMES = ("epe3d", "accs", "accr", "outliers")  # the paper's evaluation metrics (Sec. V-A), in its column order
LOWER_IS_BETTER = ("epe3d", "outliers")  # the others are better higher


def metric(family: str, name: str) -> str:
    """``<family>/<name>``, e.g. ``metric(SEEN, "epe3d")`` -> ``seen/epe3d``."""
    return f"{family}/{name}"


# train/*: the mean over the arrived clients of the loss and of each named loss term
TRAIN_LOSS = metric(TRAIN, "loss")


def train_part(name: str) -> str:
    """``train/<loss part>`` (the terms of ``ClientUpdate.loss_parts``, e.g. ``train/chamfer``)."""
    return metric(TRAIN, name)


# seen|unseen/<metric>: the global model (Local: each client's own) on the union of test splits
def eval_metric(scope: str, name: str) -> str:
    if scope not in EVAL_SCOPES:
        raise ValueError(f"evaluation scope must be one of {EVAL_SCOPES}, got {scope!r}")
    return metric(scope, name)


SEEN_EPE3D, UNSEEN_EPE3D = eval_metric(SEEN, "epe3d"), eval_metric(UNSEEN, "epe3d")
VAL = "val"


# val/seen/<metric>: the same models on each seen client's validation split (data.val_share of its training pairs,
# never its test pairs): what a search (a grid's search: section) and its schedulers read
def val_metric(name: str) -> str:
    return f"{VAL}/{eval_metric(SEEN, name)}"


VAL_EPE3D = val_metric("epe3d")
ZERO_FLOW = "zero_flow"


# zero_flow/seen|unseen/<metric>: predicting no motion on the same test points (the reference every model must beat)
def zero_flow_metric(scope: str, name: str) -> str:
    return f"{ZERO_FLOW}/{eval_metric(scope, name)}"


# client/<id>/<metric>: each client's own model on its own test split
def client_metric(client_id: str, name: str) -> str:
    return f"{CLIENT}/{client_id}/{name}"


def parse_client_metric(key: str) -> tuple[str, str] | None:
    """``client/<id>/<metric>`` -> ``(id, metric)``; None for any other key."""
    prefix = f"{CLIENT}/"
    if not key.startswith(prefix) or key.count("/") < 2:
        return None
    cid, name = key[len(prefix):].rsplit("/", 1)
    return cid, name


def client_metrics(flat: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """``{"client/<id>/<metric>": v}`` (one round's flat metrics) -> ``{id: {metric: v}}``."""
    out: dict[str, dict[str, float]] = {}
    for key, value in flat.items():
        parsed = parse_client_metric(key)
        if parsed is not None:
            out.setdefault(parsed[0], {})[parsed[1]] = float(value)
    return out


# pfl/<metric>_mean|_std: the personalised summary over clients
def pfl_metric(name: str) -> str:
    """``pfl/<name>`` for a key of ``fedrsu.fl.metric_sums.personalized_summary`` (``epe3d_mean``, ...)."""
    return metric(PFL, name)


def pfl_mean(name: str) -> str:
    return pfl_metric(f"{name}_mean")


def pfl_std(name: str) -> str:
    return pfl_metric(f"{name}_std")


# participation/*: counts of one round's clients
PARTICIPATION_SAMPLED = metric(PARTICIPATION, "sampled")
PARTICIPATION_ARRIVED = metric(PARTICIPATION, "arrived")
PARTICIPATION_DROPPED = metric(PARTICIPATION, "dropped")
PARTICIPATION_PARTIAL = metric(PARTICIPATION, "partial")
PARTICIPATION_FAILED = metric(PARTICIPATION, "failed")  # asked to train, returned no update (errors, faults, deadline misses)
# not a metric: a round's flat metrics also carry ``{"asked": [ids], "dropped": {id: reason}}`` under this key (the
# experiment's history keeps it, so the per-client failure tally survives a restore; MLflow and Tune get numbers only)
PARTICIPANTS = "participants"

# comm/*: bytes moved in one round, in total and per client
COMM_BYTES_DOWN, COMM_BYTES_UP = metric(COMM, "bytes_down"), metric(COMM, "bytes_up")
DIRECTIONS = ("down", "up")


def comm_client_bytes(client_id: str, direction: str) -> str:
    """``comm/client/<id>/bytes_down|up``."""
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    return f"{COMM}/{CLIENT}/{client_id}/bytes_{direction}"


# time/*: measured seconds (round, evaluation, actor start-up) and the simulated clock
TIME_ROUND_S = metric(TIME, "round_s")
TIME_EVAL_S = metric(TIME, "eval_s")
TIME_STARTUP_S = metric(TIME, "startup_s")
TIME_SIM_ROUND_S = metric(TIME, "sim_round_s")
TIME_SIM_CLOCK_S = metric(TIME, "sim_clock_s")
# async/*: fl.mode async, per server step: the staleness of the applied updates, the stale ones dropped, the fits in flight
ASYNC = "async"
ASYNC_STALENESS_MEAN, ASYNC_STALENESS_MAX = metric(ASYNC, "staleness_mean"), metric(ASYNC, "staleness_max")
ASYNC_STALE_DROPPED, ASYNC_IN_FLIGHT = metric(ASYNC, "stale_dropped"), metric(ASYNC, "in_flight")
STALENESS_TABLE = "staleness.csv"  # fl.mode async: the run's applied updates per staleness (a histogram)

# privacy/*: fl.privacy's guarantee and mechanism per round (epsilon so far at fl.privacy.dp.delta, the clip norm C,
# the noise multiplier z, the std of the central noise on the sum, adaptive clipping's noisy unclipped share); the
# cost of its extra protocol stages (DP's announcement, secure aggregation's keys, shares and unmasking) sits next
# to comm/* and time/*
PRIVACY = "privacy"
PRIVACY_EPSILON = metric(PRIVACY, "epsilon")
PRIVACY_CLIP_NORM = metric(PRIVACY, "clip_norm")
PRIVACY_NOISE_MULTIPLIER = metric(PRIVACY, "noise_multiplier")
PRIVACY_NOISE_STD = metric(PRIVACY, "noise_std")
PRIVACY_UNCLIPPED_SHARE = metric(PRIVACY, "unclipped_share")
COMM_PRIVACY_BYTES_UP, COMM_PRIVACY_BYTES_DOWN = metric(COMM, "privacy_bytes_up"), metric(COMM, "privacy_bytes_down")
# fl.compression: float32 bytes / encoded bytes of the round's uploads, and the mean over its arrived clients of
# the L2 norm of what encoding lost (with error feedback: of the residual each client keeps)
COMM_COMPRESSION_RATIO, COMM_ERROR_NORM = metric(COMM, "compression_ratio"), metric(COMM, "error_norm")
TIME_PRIVACY_S = metric(TIME, "privacy_s")

# fault/*: the round a restored trial continued from; the flag a trial reports just before a deterministic failure
FAULT_RESUMED_FROM_ROUND = metric(FAULT, "resumed_from_round")
FAULT_NO_RETRY = metric(FAULT, "no_retry")  # 1: the error that follows would repeat on a retry (actors.trial)
RUN_DONE = "run_done"  # 1 in a trial's last report to Tune: its run is over (every round, or its round protocol ended it)
ROUNDS_DONE = "rounds_done"  # every report to Tune: the rounds the run has done (the schedulers' time_attr)
# the float64 sum of a checkpoint's global weights, at the step of the round it follows (a checkpoint's fingerprint),
# and, on a run restored from one (a restart, a population-based-training clone), of the weights it restored
CHECKPOINT = "checkpoint"
CHECKPOINT_WEIGHTS_SUM, RESTORED_WEIGHTS_SUM = metric(CHECKPOINT, "weights_sum"), metric(CHECKPOINT, "restored_weights_sum")
# a grid's search: (fedrsu.runs.search), on the parent run: trials, rounds run against the full grid's, stopped trials
SEARCH = "search"
SEARCH_TRIALS, SEARCH_STOPPED = metric(SEARCH, "trials"), metric(SEARCH, "stopped")
SEARCH_ROUNDS_RUN, SEARCH_ROUNDS_FULL = metric(SEARCH, "rounds_run"), metric(SEARCH, "rounds_full")
SEARCH_ROUNDS_SAVED = metric(SEARCH, "rounds_saved")  # 1 - run / full: the share of trial rounds the scheduler saved
SEARCH_SUMMARY = "search_summary.json"  # parent run: each grid point's best values and metric, trials, rounds

# summary/*: whole-run figures logged once after the last round
SUMMARY_BEST_SEEN_EPE3D = metric(SUMMARY, "best_seen_epe3d")
SUMMARY_BEST_ROUND = metric(SUMMARY, "best_round")
SUMMARY_ROUNDS = metric(SUMMARY, "rounds")
SUMMARY_SIM_TIME_S = metric(SUMMARY, "sim_time_s")
SUMMARY_BYTES_UP, SUMMARY_BYTES_DOWN = metric(SUMMARY, "bytes_up"), metric(SUMMARY, "bytes_down")
SUMMARY_TRAIN_TIME_S, SUMMARY_EVAL_TIME_S = metric(SUMMARY, "train_time_s"), metric(SUMMARY, "eval_time_s")
SUMMARY_TOTALS = ((COMM_BYTES_UP, SUMMARY_BYTES_UP), (COMM_BYTES_DOWN, SUMMARY_BYTES_DOWN),
                  (TIME_ROUND_S, SUMMARY_TRAIN_TIME_S), (TIME_EVAL_S, SUMMARY_EVAL_TIME_S))  # (per-round key, its sum)
ROUND_COUNTERS = (TRAIN_LOSS, PARTICIPATION_SAMPLED)  # the first one logged counts the rounds


# --------------------------------------------------------------------------- the metrics' names in MLflow
# MLflow 3.18's UI draws a run's charts in sections named by each key's path without its last part, sorted by
# that name (case-sensitive, ``client/<id>`` before ``seen``). So in MLflow, and only there, the run's workings
# (per-client series, bytes, participation, time, checkpoints, faults, async and privacy bookkeeping) sit under
# MLFLOW_DETAIL, after the results (pfl, seen, summary, train, unseen, val, zero_flow): ``comm/bytes_up`` is
# ``zz/comm/bytes_up`` in MLflow. Everywhere else (the core's round metrics, Tune, the console) a key is itself.
MLFLOW_DETAIL = "zz"  # sorts after every result family, "zero_flow" included (MLflow allows only [A-Za-z0-9_.: /-])
DETAIL_FAMILIES = (CLIENT, COMM, PARTICIPATION, TIME, CHECKPOINT, FAULT, ASYNC, PRIVACY)


def mlflow_metric_name(key: str) -> str:
    """The name MLflow stores metric ``key`` under: ``zz/<key>`` for a key of :data:`DETAIL_FAMILIES`, else ``key``."""
    return f"{MLFLOW_DETAIL}/{key}" if "/" in key and key.split("/", 1)[0] in DETAIL_FAMILIES else key


def metric_key(mlflow_name: str) -> str:
    """The fedrsu key of a metric MLflow holds: the inverse of :func:`mlflow_metric_name`; a run of an older
    fedrsu (which logged every key as itself) reads the same."""
    prefix = f"{MLFLOW_DETAIL}/"
    return mlflow_name[len(prefix):] if mlflow_name.startswith(prefix) else mlflow_name


def mlflow_metric_names(key: str) -> tuple[str, ...]:
    """The names a run may hold ``key`` under, this fedrsu's first (a run of an older fedrsu: the key itself)."""
    return tuple(dict.fromkeys((mlflow_metric_name(key), key)))


def metric_keys(mlflow_metrics: Mapping[str, float]) -> dict[str, float]:
    """A run's MLflow metrics ``{name: value}`` -> ``{fedrsu key: value}`` (:func:`metric_key`)."""
    return {metric_key(k): v for k, v in mlflow_metrics.items()}


def latest_per_step(points: Iterable[tuple[int, int, float]]) -> list[tuple[int, float]]:
    """``(step, timestamp, value)`` of one metric -> ``[(step, value)]`` sorted by step, the latest
    value of each step (a round re-logged after a resume counts once)."""
    latest: dict[int, tuple[int, float]] = {}
    for step, ts, value in points:
        if step not in latest or ts >= latest[step][0]:
            latest[step] = (ts, value)
    return [(s, latest[s][1]) for s in sorted(latest)]


# --------------------------------------------------------------------------- tags
TAG_KIND = "fedrsu.kind"  # what a run is: KIND_SWEEP (the parent) or KIND_TRIAL (a child)
KIND_SWEEP, KIND_TRIAL = "sweep", "trial"
TAG_PARENT_RUN = "mlflow.parentRunId"  # MLflow's own nesting tag
TAG_TRIAL_ID = "fedrsu.trial_id"  # the Tune trial id (a restarted trial finds its run by it)
TAG_RESUMES = "fedrsu.resumes"  # parent run: how often the sweep was resumed
TAG_MODELS = "fedrsu.models"  # trial run: the logged model names, comma-separated
TAG_ERROR = "fedrsu.error"  # failed trial run: why, in one line (names the client, rounds and reason)
TAG_ERROR_DETERMINISTIC = "fedrsu.error_deterministic"
TAG_PHASE = "fedrsu.phase"  # a search's trial run: "search", or "then" (a best configuration rerun with a seed)
PHASE_SEARCH, PHASE_THEN = "search", "then"
TAG_POINT = "fedrsu.point"  # a search's trial run: the grid point (its trial name) it samples
TAG_SAMPLED = "fedrsu.sampled"  # a search trial's sampled values (JSON {config key: value})
TAG_TUNED = "fedrsu.tuned"  # a "then" run: the values the search chose for its point (JSON)
TAG_STOPPED_EARLY = "fedrsu.stopped_early"  # a trial a scheduler stopped: the rounds it ran
TAG_PBT_DONOR, TAG_PBT_ROUND = "fedrsu.pbt_donor", "fedrsu.pbt_round"  # a PBT clone: whose checkpoint, at which round  # "true": a retry would fail the same way (not retried)
MAX_TAG_LEN = 5000  # tag values are cut to this length

# a trial run's setting
TAG_ALGORITHM, TAG_BACKBONE, TAG_PRESET = "algorithm", "backbone", "preset"
TAG_PARTICIPATION, TAG_PARTICIPATION_FRACTION = "participation", "participation_fraction"
PARTICIPATION_TAG_FULL, PARTICIPATION_TAG_PARTIAL = "full", "partial"  # the values of TAG_PARTICIPATION
TAG_M, TAG_V, TAG_SEED = "M", "V", "seed"
TAG_GRID, TAG_TRIAL = "grid", "trial"
TRIAL_TAGS = (TAG_ALGORITHM, TAG_BACKBONE, TAG_PRESET, TAG_PARTICIPATION, TAG_PARTICIPATION_FRACTION, TAG_M, TAG_V,
              TAG_SEED, TAG_GRID, TAG_TRIAL)

# a sweep's parent run (also TAG_GRID, TAG_SCALE_PRESET and the grid's own tags). TAG_PRESET names the model
# preset of a trial run only; the parent's scale preset (sweeps/presets/<name>.yaml) is TAG_SCALE_PRESET
TAG_NUM_TRIALS, TAG_TUNE_PATH = "num_trials", "tune_path"
TAG_SCALE_PRESET = "scale_preset"
NO_PRESET = "none"

# MLflow's own run tags (``mlflow.utils.mlflow_tags``; the UI shows them): what code wrote a run
TAG_SOURCE_NAME, TAG_SOURCE_TYPE = "mlflow.source.name", "mlflow.source.type"
TAG_GIT_COMMIT, TAG_GIT_BRANCH, TAG_GIT_DIRTY = "mlflow.source.git.commit", "mlflow.source.git.branch", "mlflow.source.git.dirty"
SOURCE_NAME, SOURCE_TYPE = "fedrsu.sweep", "LOCAL"  # the entry point behind every sweep and trial run

# MLflow's experiment tag that picks the UI's layout: a model-training experiment opens on its runs (not on
# the GenAI traces page); the value is MLflow 3's ``custom_model_development`` ("Machine learning" in the UI)
TAG_EXPERIMENT_KIND, EXPERIMENT_KIND_TRAINING = "mlflow.experimentKind", "custom_model_development"
# MLflow 3.18's UI picks its layout from the sidebar's GenAI / Model-training switch (the ``workflowType`` URL
# parameter, else the browser's last choice, else GenAI) and not from the tag: the link that opens on the runs
UI_WORKFLOW_PARAM = "workflowType=machine_learning"


def ui_view_key(grid_name: str) -> str:
    """The share key of grid ``grid_name``'s runs view in the MLflow UI (``actors.runs_view``)."""
    return "fedrsu-" + re.sub(r"[^A-Za-z0-9_-]+", "-", grid_name).strip("-")


def ui_runs_path(experiment_id: str, view: str | None = None, charts: bool = False) -> str:
    """The ``mlflow ui`` path (after ``http://HOST:PORT/``) of an experiment's runs table (``charts``: its chart
    view); ``view``: the share key of a saved view of it (``actors.runs_view``: a sweep's trials, its columns and
    sort, its chart sections)."""
    return (f"#/experiments/{experiment_id}/runs?{UI_WORKFLOW_PARAM}" + (f"&viewStateShareKey={view}" if view else "")
            + ("&compareRunsMode=CHART" if charts else ""))


def ui_run_charts_path(experiment_id: str, run_id: str) -> str:
    """The ``mlflow ui`` path of a run's chart view (its *Model metrics* tab)."""
    return f"#/experiments/{experiment_id}/runs/{run_id}/model-metrics"

# a run's dataset inputs (``mlflow.log_input``): one per client shard file, its context the split
TAG_DATASET_CONTEXT = "mlflow.data.context"  # MLflow's input tag: "train" or "test"
DATASET_SOURCE_TYPE = "local"


def dataset_name(client_id: str, split: str) -> str:
    """The MLflow dataset name of a client's shard: ``<client id>/<split>``."""
    return f"{client_id}/{split}"


def participation_tag(fraction: float) -> str:
    return PARTICIPATION_TAG_FULL if fraction >= 1.0 else PARTICIPATION_TAG_PARTIAL


def tag_filter(tag: str, value: str) -> str:
    """An MLflow ``search_runs`` filter clause matching runs whose ``tag`` equals ``value``."""
    return f"tags.`{tag}` = '{value}'"


def models_tag(names: Iterable[str]) -> str:
    return ",".join(names)


def parse_models_tag(value: str | None) -> list[str]:
    return [m for m in (value or "").split(",") if m]


# --------------------------------------------------------------------------- params
# A run's params are its flattened config (``fedrsu.common.configtools.flatten``); the setting tags
# mirror these params, which readers fall back to for runs without the tags.
PARAM_HPARAMS_PREFIX = "fl.hparams."  # the algorithm's hyperparameters: fl.hparams.<name>
TAG_PARAMS = {TAG_ALGORITHM: "fl.algorithm", TAG_BACKBONE: "model.backbone", TAG_PRESET: "model.preset",
              TAG_PARTICIPATION_FRACTION: "fl.participation", TAG_M: "loss.multimodal_clients",
              TAG_V: "data.vehicle_clients", TAG_SEED: "seed"}
PARAM_CLIENTS, PARAM_UNSEEN_CLIENTS = "data.clients", "data.unseen_clients"
PARAM_COMPRESSION_UPLOAD = "fl.compression.upload"  # the upload codec's spec (none, bf16, topk:0.1+int8, ...)
PARAM_COMPRESSION_DOWNLOAD = "fl.compression.download"  # the download codec's spec
PARAM_COMPRESSION_ERROR_FEEDBACK = "fl.compression.error_feedback"  # True: the upload keeps an error-feedback residual


def compression_label(params: Mapping[str, str]) -> str:
    """A run's ``fl.compression`` (from its MLflow params) in a few characters: ``none``, ``bf16``,
    ``topk:0.1+int8 + EF`` (error feedback), ``bf16, download fp16``."""
    up = params.get(PARAM_COMPRESSION_UPLOAD, "none")
    ef = " + EF" if params.get(PARAM_COMPRESSION_ERROR_FEEDBACK) == "True" else ""
    down = params.get(PARAM_COMPRESSION_DOWNLOAD, "none")
    return f"{up}{ef}" + ("" if down == "none" else f", download {down}")

# --------------------------------------------------------------------------- artifacts
CONFIG_ARTIFACT = "config.yaml"  # the trial's exact config
ROUNDS_DIR = "rounds"  # one participation record per round
CLIENT_TABLE = "client_metrics.csv"  # the last round's per-client metrics, one row per client
CLIENT_TABLE_JSON = "client_metrics.json"  # the same as {id: {metric: value}}
MODEL_DIR = "model"  # final models: model/global.npz, model/client/<id>.npz
GLOBAL_MODEL = "global"
# the same final models as MLflow models (the backbone module, pickled; pytorch and pyfunc flavours):
# ``runs:/<run id>/<grid>-<algorithm>-<backbone>`` is the global one, ``runs:/<run id>/client-<id>`` a client's own
# (Local) or personal (pFL) one (:func:`mlflow_model_name`); ``model``: the global one of a run without those tags
MLFLOW_MODEL = "model"
TAG_MODEL_CLIENT = "fedrsu.client"  # a client's logged model: the client id
TAG_MODEL = "fedrsu.model"  # a logged model: its fedrsu name (``global``, ``client/<id>``)
# a registered model version (``python -m fedrsu.sweep --register-model NAME``): the trial that trained it
TAG_VERSION_RUN_ID = "run_id"
TAG_REGISTER_ERROR = "fedrsu.register_error"  # trial run: why its global model could not be registered
VERSION_TAGS = (TAG_ALGORITHM, TAG_SEED)  # copied from the trial run's tags, with TAG_VERSION_RUN_ID
CLIENT_FAILURES_TABLE = "client_failures.csv"  # per client: rounds asked, failed, late, which, last reason
DROPPED_TABLE = "dropped_clients.csv"  # one row per (round, client) that did not arrive: cause and reason
CLIENT_FAILURES_COLUMNS = ("client", "asked", "failed", "late", "failed_rounds", "last_round", "last_reason")
DROPPED_COLUMNS = ("round", "client", "cause", "reason")
# the causes of DROPPED_TABLE: the client's code raised, its actor died or restarted (a runtime fault), it missed
# the real round deadline, or it was sampled but never asked to train (unavailable, straggler policy)
CAUSE_ERROR, CAUSE_FAULT, CAUSE_LATE, CAUSE_NOT_TRAINED = "error", "fault", "late", "not trained"
CAUSE_STALE = "stale"  # fl.mode async: it trained, but missed more server steps than fl.async.max_staleness (not counted)
CAUSE_OFFLINE = "offline"  # fl.stragglers.trace: it went off line before it would have finished (not counted)
COUNTED_CAUSES = (CAUSE_ERROR, CAUSE_FAULT)  # the failures that count against a client (fl.max_client_failure_share)


def round_artifact(round_index: int) -> str:
    """``rounds/round_NNNN.json``."""
    return f"{ROUNDS_DIR}/round_{int(round_index):04d}.json"


def client_model(client_id: str) -> str:
    """The model name of a client's personal model: ``client/<id>``."""
    return f"{CLIENT}/{client_id}"


def model_artifact(name: str) -> str:
    """Artifact path of a logged model: ``global`` -> ``model/global.npz``."""
    return f"{MODEL_DIR}/{name}.npz"


MLFLOW_NAME_FORBIDDEN = re.compile(r"[/:.%\"'\s]")  # what MLflow refuses in a logged model's name (and blanks)


def mlflow_model_name(name: str, run_tags: Mapping[str, str] | None = None) -> str:
    """The MLflow model name of a logged model: ``global`` -> ``<grid>-<algorithm>-<backbone>`` from the trial run's
    tags (``model`` when the run lacks them), ``client/<id>`` -> ``client-<id>``; the characters MLflow refuses in
    model names (``/ : . % " '``, and blanks) become ``-``."""
    if name == GLOBAL_MODEL:
        parts = [(run_tags or {}).get(t) for t in (TAG_GRID, TAG_ALGORITHM, TAG_BACKBONE)]
        return MLFLOW_NAME_FORBIDDEN.sub("-", "-".join(parts)) if all(parts) else MLFLOW_MODEL
    prefix = f"{CLIENT}/"
    if not name.startswith(prefix) or len(name) == len(prefix):
        raise ValueError(f"a model name is '{GLOBAL_MODEL}' or '{CLIENT}/<id>', got {name!r}")
    return f"{CLIENT}-" + MLFLOW_NAME_FORBIDDEN.sub("-", name[len(prefix):])


def model_uri(run_id: str, name: str = GLOBAL_MODEL, run_tags: Mapping[str, str] | None = None) -> str:
    """``runs:/<run id>/<MLflow model name>``: what ``mlflow.pyfunc.load_model`` and ``mlflow.pytorch.load_model``
    take (``run_tags``: the run's tags, which name its global model)."""
    return f"runs:/{run_id}/{mlflow_model_name(name, run_tags)}"


def registered_model_name_error(name: str) -> str | None:
    """Why ``name`` cannot name a registered model (MLflow refuses ``/`` and ``:``), or None."""
    if not name.strip():
        return "a registered model needs a non-empty name"
    if name != name.strip() or re.search(r"[/:]", name):
        return f"{name!r} cannot name a registered model: no '/', ':' or surrounding blanks (e.g. fedrsu-smoke)"
    return None


# --------------------------------------------------------------------------- a sweep's parent run, after the sweep
SWEEP = "sweep"
SWEEP_TRIALS, SWEEP_FINISHED, SWEEP_FAILED = metric(SWEEP, "trials"), metric(SWEEP, "finished"), metric(SWEEP, "failed")
SWEEP_WALL_S = metric(SWEEP, "wall_s")
SWEEP_BEST_SEEN_EPE3D = metric(SWEEP, "best_seen_epe3d")  # the best final seen epe3d of the finished trials
COMPARISON_TABLE = "comparison_table.txt"  # the table the sweep prints (dashboards.tables.comparison_table)
SWEEP_SUMMARY = "sweep_summary.json"  # counts, wall time, errors, where the Tune state is
REPORT_DIR = "report"  # the sweep's report (dashboards.report): report.html, report.md, runs.csv, figures/


def client_table_csv(flat: Mapping[str, Any]) -> str:
    """The :data:`CLIENT_TABLE` of one round's flat metrics (``client`` column, then metric names)."""
    per_client = client_metrics(flat)
    names = sorted({k for m in per_client.values() for k in m})
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow([CLIENT, *names])
    for cid in sorted(per_client):
        w.writerow([cid, *(f"{per_client[cid][n]:.6g}" if n in per_client[cid] else "" for n in names)])
    return buf.getvalue()


def read_client_table(text: str) -> dict[str, dict[str, float]]:
    """:data:`CLIENT_TABLE` text -> ``{id: {metric: value}}``."""
    rows = list(csv.DictReader(io.StringIO(text)))
    return {r[CLIENT]: {k: float(v) for k, v in r.items() if k != CLIENT and v != ""} for r in rows}


def _rounds_cell(rounds: Iterable[int]) -> str:
    return " ".join(str(int(r)) for r in rounds)


def write_table(columns: tuple[str, ...], rows: Iterable[Mapping[str, Any]]) -> str:
    """CSV text of ``rows`` (dicts keyed by ``columns``; lists of rounds as space-separated numbers)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(columns)
    for row in rows:
        w.writerow([_rounds_cell(v) if isinstance(v, (list, tuple)) else v for v in (row.get(c, "") for c in columns)])
    return buf.getvalue()


def read_client_failures(text: str) -> dict[str, dict[str, Any]]:
    """:data:`CLIENT_FAILURES_TABLE` text -> ``{id: {asked, failed, late: int, failed_rounds: [int], last_round,
    last_reason}}``."""
    out = {}
    for r in csv.DictReader(io.StringIO(text)):
        out[r["client"]] = {"asked": int(r["asked"]), "failed": int(r["failed"]), "late": int(r["late"]),
                            "failed_rounds": [int(x) for x in r["failed_rounds"].split()],
                            "last_round": int(r["last_round"]) if r["last_round"] else None, "last_reason": r["last_reason"]}
    return out


def read_dropped_table(text: str) -> list[dict[str, Any]]:
    """:data:`DROPPED_TABLE` text -> ``[{round: int, client, cause, reason}]`` in round order."""
    return [{**r, "round": int(r["round"])} for r in csv.DictReader(io.StringIO(text))]


# --------------------------------------------------------------------------- the store
DEFAULT_STORE = "mlflow.db"


def default_tracking_uri(project_dir: str | Path) -> str:
    """The SQLite store of a project directory: ``sqlite:///<dir>/mlflow.db``."""
    return f"sqlite:///{Path(project_dir).resolve() / DEFAULT_STORE}"
