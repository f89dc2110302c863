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
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass
from typing import Any

import ray
from ray import tune

from fedrsu import tracking_schema as S
from fedrsu.config import ExperimentConfig

from actors.checkpoint_store import load_checkpoint, save_checkpoint
from actors.launch import start_server
from actors.resources import TrialResources
from actors.tracking import TrialRun, numeric_metrics

SWEEP_KEY = "fedrsu_sweep"  # what every trial of a sweep shares: tracking store, parent run, grid name
TRIAL_KEY = "fedrsu_planned"  # this trial's PlannedTrial


@dataclass(frozen=True)
class PlannedTrial:
    """A trial's validated config and its resources, derived once by the driver and passed down
    (placement-group factory, trial, server actor, client actors) without being derived again."""

    config: ExperimentConfig
    resources: TrialResources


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


def fedrsu_trial(tune_config: dict[str, Any]) -> None:
    sweep = tune_config[SWEEP_KEY]
    planned: PlannedTrial = tune_config[TRIAL_KEY]
    cfg, res = planned.config, planned.resources
    ctx = tune.get_context()
    trial_name, trial_id = ctx.get_trial_name(), ctx.get_trial_id()
    restored = None
    if (ckpt := tune.get_checkpoint()) is not None:
        with ckpt.as_directory() as d:
            restored = load_checkpoint(d)
    run_id = restored.meta.get("mlflow_run_id") if restored else None
    run_id = run_id or existing_run_id(sweep["tracking_uri"], sweep["experiment_id"], sweep["parent_run_id"], trial_id)
    run = TrialRun(sweep["tracking_uri"], sweep["experiment_id"], sweep["parent_run_id"], trial_name,
                   tags={**trial_tags(cfg, sweep["grid"], trial_name), S.TAG_TRIAL_ID: trial_id}, params=cfg.to_dict(),
                   run_id=run_id)
    if run_id is None:
        run.log_dict(cfg.to_dict(), S.CONFIG_ARTIFACT)
    handle = start_server(cfg, res, name=server_actor_name(trial_id))
    server = handle.actor
    status = "FAILED"
    try:
        info = ray.get(server.info.remote())
        start = 0
        if restored is not None:
            ray.get(server.restore.remote(restored.state))
            start = restored.state["round"]
        run.log_metrics({S.TIME_STARTUP_S: info["startup_s"], S.FAULT_RESUMED_FROM_ROUND: start}, step=start)
        metrics = None
        for r in range(start, cfg.fl.rounds):
            metrics, record = ray.get(server.step_record.remote())
            run.log_metrics(metrics, step=metrics[S.ROUND])
            run.log_dict(record, S.round_artifact(metrics[S.ROUND]))
            last = r + 1 == cfg.fl.rounds
            if last or (r + 1) % cfg.runtime.checkpoint_every == 0:
                state = ray.get(server.checkpoint.remote())
                with tempfile.TemporaryDirectory() as d:
                    save_checkpoint(d, state, {"mlflow_run_id": run.run_id, "trial_id": trial_id, "trial": trial_name})
                    tune.report(numeric_metrics(metrics), checkpoint=tune.Checkpoint.from_directory(d))
            else:
                tune.report(numeric_metrics(metrics))
        if metrics is not None:  # summary, per-client table and final model(s) as artifacts
            run.log_final(metrics, ray.get(server.final_models.remote()))
        status = "FINISHED"
    finally:
        run.finish(status)
        handle.stop()
