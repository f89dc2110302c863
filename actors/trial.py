"""The Ray Tune trainable of one FL trial: a server actor driving its client actors.

The trial reserves its actors' CPUs in its placement group (bundles from
``actors.resources``); the server actor and the client actors it creates are captured
into that group. Every round is reported with ``ray.tune.report`` and logged to the
trial's MLflow child run.
"""
from __future__ import annotations

from typing import Any

import ray
from ray import tune

from fedrsu.grid import trial_config

from actors.launch import num_client_actors, start_server
from actors.resources import derive_resources
from actors.tracking import TrialRun, numeric_metrics

SWEEP_KEY = "fedrsu_sweep"


def trial_tags(cfg, grid: str, trial_name: str) -> dict[str, str]:
    return {
        "algorithm": cfg.fl.algorithm, "backbone": cfg.model.backbone, "preset": cfg.model.preset,
        "participation": "full" if cfg.fl.participation >= 1.0 else "partial",
        "participation_fraction": f"{cfg.fl.participation:g}", "M": str(cfg.loss.multimodal_clients),
        "V": str(cfg.data.vehicle_clients), "seed": str(cfg.seed), "grid": grid, "trial": trial_name,
    }


def fedrsu_trial(tune_config: dict[str, Any]) -> None:
    sweep = tune_config[SWEEP_KEY]
    axes = {k: tune_config[k] for k in sweep["axes"]}
    cfg = trial_config(sweep["base"], axes)
    res = derive_resources(cfg, num_client_actors(cfg), sweep["node_cpus"])
    trial_name = tune.get_context().get_trial_name()
    run = TrialRun(sweep["tracking_uri"], sweep["experiment_id"], sweep["parent_run_id"], trial_name,
                   tags=trial_tags(cfg, sweep["grid"], trial_name), params=cfg.to_dict())
    run.log_dict(cfg.to_dict(), "config.yaml")
    handle = start_server(cfg, res)
    server = handle.actor
    status = "FAILED"
    try:
        info = ray.get(server.info.remote())
        run.log_metrics({"time/startup_s": info["startup_s"]}, step=0)
        while not ray.get(server.done.remote()):
            metrics = ray.get(server.step.remote())
            run.log_metrics(metrics, step=metrics["round"])
            tune.report(numeric_metrics(metrics))
        status = "FINISHED"
    finally:
        run.finish(status)
        handle.stop()
