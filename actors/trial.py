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
from typing import Any

import ray
from ray import tune

from fedrsu.grid import trial_config

from actors.checkpoint_store import load_checkpoint, save_checkpoint
from actors.launch import num_client_actors, start_server
from actors.resources import derive_resources
from actors.tracking import TrialRun, numeric_metrics

SWEEP_KEY = "fedrsu_sweep"
TRIAL_ID_TAG = "fedrsu.trial_id"


def trial_tags(cfg, grid: str, trial_name: str) -> dict[str, str]:
    return {
        "algorithm": cfg.fl.algorithm, "backbone": cfg.model.backbone, "preset": cfg.model.preset,
        "participation": "full" if cfg.fl.participation >= 1.0 else "partial",
        "participation_fraction": f"{cfg.fl.participation:g}", "M": str(cfg.loss.multimodal_clients),
        "V": str(cfg.data.vehicle_clients), "seed": str(cfg.seed), "grid": grid, "trial": trial_name,
    }


def server_actor_name(trial_id: str) -> str:
    """The server actor's Ray name (fault drills and tooling find it by this)."""
    return f"fedrsu-server-{trial_id}"


def existing_run_id(tracking_uri: str, experiment_id: str, parent_run_id: str, trial_id: str) -> str | None:
    """The MLflow run an earlier attempt of this trial created, if any."""
    from mlflow.tracking import MlflowClient

    runs = MlflowClient(tracking_uri).search_runs(
        [experiment_id], filter_string=f"tags.`{TRIAL_ID_TAG}` = '{trial_id}' and tags.`mlflow.parentRunId` = '{parent_run_id}'",
        max_results=1)
    return runs[0].info.run_id if runs else None


def fedrsu_trial(tune_config: dict[str, Any]) -> None:
    sweep = tune_config[SWEEP_KEY]
    axes = {k: tune_config[k] for k in sweep["axes"]}
    cfg = trial_config(sweep["base"], axes)
    res = derive_resources(cfg, num_client_actors(cfg), sweep["node_cpus"])
    ctx = tune.get_context()
    trial_name, trial_id = ctx.get_trial_name(), ctx.get_trial_id()
    restored = None
    if (ckpt := tune.get_checkpoint()) is not None:
        with ckpt.as_directory() as d:
            restored = load_checkpoint(d)
    run_id = restored.meta.get("mlflow_run_id") if restored else None
    run_id = run_id or existing_run_id(sweep["tracking_uri"], sweep["experiment_id"], sweep["parent_run_id"], trial_id)
    run = TrialRun(sweep["tracking_uri"], sweep["experiment_id"], sweep["parent_run_id"], trial_name,
                   tags={**trial_tags(cfg, sweep["grid"], trial_name), TRIAL_ID_TAG: trial_id}, params=cfg.to_dict(),
                   run_id=run_id)
    if run_id is None:
        run.log_dict(cfg.to_dict(), "config.yaml")
    handle = start_server(cfg, res, name=server_actor_name(trial_id))
    server = handle.actor
    status = "FAILED"
    try:
        info = ray.get(server.info.remote())
        start = 0
        if restored is not None:
            ray.get(server.restore.remote(restored.state))
            start = restored.state["round"]
        run.log_metrics({"time/startup_s": info["startup_s"], "fault/resumed_from_round": start}, step=start)
        metrics = None
        for r in range(start, cfg.fl.rounds):
            metrics, record = ray.get(server.step_record.remote())
            run.log_metrics(metrics, step=metrics["round"])
            run.log_dict(record, f"rounds/round_{metrics['round']:04d}.json")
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
