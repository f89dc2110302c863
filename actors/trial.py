"""The Ray Tune trainable of one FL trial: a server actor driving its client actors.

The trial reserves its actors' CPUs in its placement group (bundles from
``actors.resources``); the server actor and the client actors it creates are captured
into that group. Every round is reported with ``ray.tune.report`` and logged to the
trial's MLflow child run, with its participation record as an artifact
(``rounds/round_NNNN.json``). Every ``runtime.checkpoint_every`` rounds (and after the last)
the report carries a round checkpoint (:mod:`actors.checkpoint_store`). A restarted trial
(``tune.FailureConfig(max_failures=...)``, or ``Tuner.restore``) continues from its last
checkpoint and keeps logging into the same MLflow run: the run id is in the checkpoint, and a
trial that failed before its first checkpoint finds its run by the ``fedrsu.trial_id`` tag.

After the last round the run gets its final model(s) as ``model/<name>.npz`` and as MLflow PyTorch
models (``runs:/<run id>/model``; Local and personalised algorithms: each client's, ``client-<id>``),
and, once, the client shards as dataset inputs (``actors.tracking``).

Every round also rewrites the run's client-failure and dropped-client tables
(``client_failures.csv``, ``dropped_clients.csv``) from the server's tally (part of its checkpoint).
The trial runs rounds until the server says the run is done (:class:`TrialLoop`), so a run that its
round protocol ends early (``fl.privacy.dp.on_target: stop``) ends here at the same round as in process. A failed trial's run ends FAILED with its
reason in the ``fedrsu.error`` tag; a failure that a retry would repeat (bad config, bad data,
a client failing every round: :func:`failure_of`) is raised as :class:`DeterministicTrialError`
right after a result flagged ``fault/no_retry``, which :class:`NoRetryOnDeterministicErrors`
(a Tune callback of the driver) turns into "do not retry": Tune's ``FailureConfig`` retries every
error and cannot filter them by type.
"""
from __future__ import annotations

import sys
import tempfile
import json
from dataclasses import dataclass, field
from typing import Any, Mapping

import ray
from ray import tune
from ray.exceptions import RayActorError, RayTaskError

from fedrsu.common import tracking_schema as S
from fedrsu.config import ConfigError, ExperimentConfig
from fedrsu.fl.experiment import CheckpointError
from fedrsu.fl.round import ClientFailuresError

from actors.checkpoint_store import load_checkpoint, save_checkpoint
from actors.launch import start_server
from actors.resources import TrialResources
from actors.tracking import TrialRun, numeric_metrics, shard_datasets, shard_example

SWEEP_KEY = "fedrsu_sweep"  # what every trial of a sweep shares: tracking store, parent run, grid name
TRIAL_KEY = "fedrsu_planned"  # this trial's PlannedTrial


SEARCH_KEY = "fedrsu_search"  # a search trial's sampled values, {config key: value} (actors.search)


@dataclass(frozen=True)
class PlannedTrial:
    """A trial's validated config and its resources, derived once by the driver and passed down
    (placement-group factory, trial, server actor, client actors) without being derived again; ``tags``: extra
    MLflow tags of its run (a search's phase and grid point)."""

    config: ExperimentConfig
    resources: TrialResources
    tags: Mapping[str, str] = field(default_factory=dict)


def trial_tags(cfg, grid: str, trial_name: str) -> dict[str, str]:
    return {
        S.TAG_ALGORITHM: cfg.fl.algorithm, S.TAG_BACKBONE: cfg.model.backbone, S.TAG_PRESET: cfg.model.preset,
        S.TAG_PARTICIPATION: S.participation_tag(cfg.fl.participation),
        S.TAG_PARTICIPATION_FRACTION: f"{cfg.fl.participation:g}", S.TAG_M: str(cfg.loss.multimodal_clients),
        S.TAG_V: str(cfg.data.vehicle_clients), S.TAG_SEED: str(cfg.seed), S.TAG_GRID: grid, S.TAG_TRIAL: trial_name,
    }


def server_actor_name(trial_id: str) -> str:
    """The server actor's Ray name (fault drills and tooling find it by this)."""
    return f"fedrsu-server-{trial_id}"


def existing_run_id(tracking_uri: str, experiment_id: str, parent_run_id: str, trial_id: str) -> str | None:
    """The MLflow run an earlier attempt of this trial created, if any."""
    from mlflow.tracking import MlflowClient

    runs = MlflowClient(tracking_uri).search_runs(
        [experiment_id], filter_string=f"{S.tag_filter(S.TAG_TRIAL_ID, trial_id)} and {S.tag_filter(S.TAG_PARENT_RUN, parent_run_id)}",
        max_results=1)
    return runs[0].info.run_id if runs else None


def log_shard_inputs(run: TrialRun, cfg) -> None:
    """The trial's shards as the run's dataset inputs, once per run (a restarted attempt logs none again)."""
    try:
        if not run.has_inputs():
            run.log_datasets(shard_datasets(cfg.data))
    except Exception as exc:  # noqa: BLE001 - lineage must not fail a trial that can train
        print(f"fedrsu: could not log the trial's dataset inputs in MLflow: {exc}", file=sys.stderr)


class DeterministicTrialError(RuntimeError):
    """A trial failure that a retry would repeat (bad config, bad data, a client that fails every round);
    the message is the reason. Raised right after a ``fault/no_retry`` result (see the module doc)."""


class NoRetryOnDeterministicErrors(tune.Callback):
    """Driver-side: a trial that reports :data:`~fedrsu.common.tracking_schema.FAULT_NO_RETRY` gets
    ``max_failures = 0``, so the :class:`DeterministicTrialError` it raises next is not retried
    (Tune handles a trial's results in order, the error after its last result)."""

    def on_trial_result(self, iteration, trials, trial, result, **info):
        if result.get(S.FAULT_NO_RETRY):
            trial.max_failures = 0


def _cause(exc: BaseException) -> BaseException:
    """The user exception behind (nested) Ray task errors (the error itself otherwise)."""
    while isinstance(exc, RayTaskError) and exc.cause is not None:
        exc = exc.cause
    return exc


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in str(text).splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def failure_of(exc: BaseException) -> tuple[str, bool]:
    """``(reason in one line, deterministic)`` of the exception that ends a trial. Deterministic: a config or
    checkpoint error, and an error that says so itself (``deterministic``: a client-failure verdict, an
    all-clients failure or a client start failure whose failures were all errors of the clients' own code).
    A server actor whose process failed while starting is a runtime fault (it keeps the errors of its own
    start, :class:`~actors.server_actor.ServerActor`)."""
    cause = _cause(exc)
    if isinstance(cause, (ConfigError, CheckpointError)):
        return f"{type(cause).__name__}: {cause}", True
    flag = getattr(cause, "deterministic", None)
    if isinstance(flag, bool):  # ClientFailuresError, AllClientsFailed, ClientStartError
        return f"{type(cause).__name__}: {cause}", flag
    if isinstance(cause, RayActorError) and cause.actor_init_failed:
        return f"the server actor failed to start: {_last_line(str(cause))}", False
    return f"{type(cause).__name__}: {_last_line(str(cause)) or type(cause).__name__}", False


def open_trial_run(sweep: dict[str, Any], cfg: ExperimentConfig, trial_name: str, trial_id: str, restored) -> TrialRun:
    """The trial's MLflow child run: the one of its checkpoint or of an earlier attempt, else a new one
    (with the config as an artifact). A checkpoint of another trial (a population-based-training clone's donor)
    names the donor's run, not this one's."""
    own = restored is not None and restored.meta.get("trial_id", trial_id) == trial_id
    run_id = restored.meta.get("mlflow_run_id") if own else None
    run_id = run_id or existing_run_id(sweep["tracking_uri"], sweep["experiment_id"], sweep["parent_run_id"], trial_id)
    run = TrialRun(sweep["tracking_uri"], sweep["experiment_id"], sweep["parent_run_id"], trial_name,
                   tags={**trial_tags(cfg, sweep["grid"], trial_name), S.TAG_TRIAL_ID: trial_id}, params=cfg.to_dict(),
                   run_id=run_id)
    if run_id is None:
        run.log_dict(cfg.to_dict(), S.CONFIG_ARTIFACT)
    return run


class TrialLoop:
    """One trial's rounds on its server actor, until the server says the run is done (the one run loop:
    ``Experiment.done``): each round logged to MLflow, reported to Tune, checkpointed every
    ``runtime.checkpoint_every`` rounds and after the last."""

    def __init__(self, server: Any, run: TrialRun, cfg: ExperimentConfig, meta: dict[str, str],
                 register_model: str | None = None):
        self.server, self.run, self.cfg, self.meta = server, run, cfg, meta
        self.register_model = register_model  # the registered model the final global model joins (None: none)
        self.tables: dict[str, str] = {}  # the failure tables of the last round (the server's tally)
        self.validation: dict[str, float] = {}  # the last val/* metrics: every report carries them (the schedulers')
        self.rounds_done, self.completed = 0, False

    def start(self, restored, allowed_changes: tuple[str, ...] = ()) -> int:
        """Start (or, from ``restored``, continue) the run; the round it starts at. ``allowed_changes``: the
        searched keys, which a population-based-training clone changes against its donor's checkpoint."""
        info = ray.get(self.server.info.remote())
        start = 0
        if restored is not None:
            ray.get(self.server.restore.remote(restored.state, allowed_changes))
            start = restored.state["round"]
            self.run.log_metrics({S.RESTORED_WEIGHTS_SUM: weights_sum(restored.state["params"])}, step=start)
        self.run.log_metrics({S.TIME_STARTUP_S: info["startup_s"], S.FAULT_RESUMED_FROM_ROUND: start}, step=start)
        log_shard_inputs(self.run, self.cfg)  # the clients have their shards now (synthetic ones generated on this node)
        return start

    def rounds(self) -> dict[str, Any] | None:
        """Every round left, the run's final models logged after the last; its metrics (None when none was left)."""
        metrics, done = None, ray.get(self.server.done.remote())
        while not done:
            report = ray.get(self.server.step_report.remote())
            metrics, done, self.tables = report.metrics, report.done, report.tables
            r = metrics[S.ROUND]
            self.rounds_done = r + 1
            self.run.log_metrics(metrics, step=r)
            self.run.log_dict(report.record, S.round_artifact(r))
            self.run.log_tables(report.tables)
            if done:  # before the last report: a scheduler may stop the trial at any report (Tune exits its thread)
                self.finish(metrics)
                self.completed = True
            self.validation.update({k: v for k, v in numeric_metrics(metrics).items() if k.startswith(S.VAL + "/")})
            reported = {**self.validation, **numeric_metrics(metrics), S.ROUNDS_DONE: float(r + 1),
                        **({S.RUN_DONE: 1.0} if done else {})}
            if done or (r + 1) % self.cfg.runtime.checkpoint_every == 0:
                state = ray.get(self.server.checkpoint.remote())
                self.run.log_metrics({S.CHECKPOINT_WEIGHTS_SUM: weights_sum(state["params"])}, step=r)
                with tempfile.TemporaryDirectory() as d:
                    save_checkpoint(d, state, {"mlflow_run_id": self.run.run_id, **self.meta})
                    tune.report(reported, checkpoint=tune.Checkpoint.from_directory(d))
            else:
                tune.report(reported)
        return metrics

    def finish(self, metrics: dict[str, Any]) -> None:
        """Summary, per-client table and final model(s) as npz and as MLflow models (the global one registered
        under ``register_model`` when set)."""
        models = ray.get(self.server.final_models.remote())
        self.run.log_final(metrics, models, model_config=self.cfg.model, input_example=shard_example(self.cfg.data),
                           register_as=self.register_model)

    def fail(self, exc: Exception) -> None:
        """Record why the trial ends (and the failure tables) in its run. A deterministic failure is raised
        here as :class:`DeterministicTrialError` (after the result that stops its retry); the caller
        re-raises any other."""
        if self.run.stopped_early():  # a scheduler stopped it and Tune is tearing it down: not a failure
            return
        reason, deterministic = failure_of(exc)
        verdict = _cause(exc)
        tables = self.tables
        if isinstance(verdict, ClientFailuresError) and verdict.failures is not None:
            tables = verdict.failures.tables()  # includes the round that failed the trial
        try:
            self.run.record_error(reason, deterministic)
            if tables:
                self.run.log_tables(tables)
        except Exception as record_exc:  # noqa: BLE001 - the trial's own error is the one to raise
            print(f"fedrsu: could not record the trial's error in MLflow: {record_exc}", file=sys.stderr)
        if not deterministic:
            return
        tune.report({S.FAULT_NO_RETRY: 1.0})
        raise DeterministicTrialError(reason) from exc


def _restored_checkpoint():
    if (ckpt := tune.get_checkpoint()) is None:
        return None
    with ckpt.as_directory() as d:
        return load_checkpoint(d)


def weights_sum(params: Mapping[str, Any]) -> float:
    """The float64 sum of every weight: a checkpoint's fingerprint (equal weights, equal sums)."""
    import numpy as np

    return float(sum(np.asarray(v, dtype=np.float64).sum() for v in params.values()))


def sampled_values(tune_config: Mapping[str, Any]) -> dict[str, Any]:
    """A search trial's sampled values (plain Python numbers; numpy's as Tune and Optuna hand them out)."""
    return {k: v.item() if hasattr(v, "item") else v for k, v in (tune_config.get(SEARCH_KEY) or {}).items()}


def run_tags(planned: PlannedTrial, sampled: Mapping[str, Any], restored, trial_id: str) -> dict[str, str]:
    """The trial run's extra tags: the planned ones, its sampled values, and (a population-based-training clone)
    whose checkpoint it continues from and at which round."""
    tags = dict(planned.tags)
    if sampled:
        tags[S.TAG_SAMPLED] = json.dumps(sampled, sort_keys=True)
    donor = restored.meta.get("trial_id") if restored is not None else None
    if donor not in (None, trial_id):
        tags.update({S.TAG_PBT_DONOR: donor, S.TAG_PBT_ROUND: str(restored.state["round"])})
    return tags


def fedrsu_trial(tune_config: dict[str, Any]) -> None:
    sweep = tune_config[SWEEP_KEY]
    planned: PlannedTrial = tune_config[TRIAL_KEY]
    sampled = sampled_values(tune_config)
    cfg, res, start_error = planned.config, planned.resources, None
    if sampled:
        try:
            cfg = cfg.with_overrides(sampled)
        except ConfigError as exc:  # raised below, once the run can record it
            start_error = exc
    ctx = tune.get_context()
    trial_name, trial_id = ctx.get_trial_name(), ctx.get_trial_id()
    restored = _restored_checkpoint()
    handle = None
    try:  # the server and its client actors start while the MLflow run is prepared
        if start_error is None:
            handle = start_server(cfg, res, name=server_actor_name(trial_id))
    except Exception as exc:  # noqa: BLE001 - raised below, once the run can record it
        start_error = exc
    try:
        run = open_trial_run(sweep, cfg, trial_name, trial_id, restored)
        run.set_tags(run_tags(planned, sampled, restored, trial_id))
    except BaseException:
        if handle is not None:
            handle.stop()  # a reused trainable process must not keep this trial's actors
        raise
    loop = TrialLoop(handle.actor if handle else None, run, cfg, {"trial_id": trial_id, "trial": trial_name},
                     register_model=sweep.get("register_model"))
    status = "FAILED"
    try:
        if start_error is not None:
            raise start_error
        loop.start(restored, tuple(sampled))
        loop.rounds()
        status = "FINISHED"
    except SystemExit:  # Tune stopped the trial at a report: a scheduler's stop (the driver's StoppedTrials callback
        # then ends its run FINISHED, tagged), a PBT pause or an interrupted sweep (both resume into this run)
        status = "FINISHED" if loop.completed else "KILLED"
        raise
    except Exception as exc:
        loop.fail(exc)
        raise
    finally:
        run.finish(status)
        if handle is not None:
            handle.stop()
