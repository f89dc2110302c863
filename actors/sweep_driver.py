"""The sweep driver: expand a grid, start/connect Ray, set up MLflow, run a Tune grid.

Runs on the machine that launched ``python -m fedrsu.sweep`` (or, under ``ray job
submit``, on the head node). It validates every trial and its resources before the first
actor starts, so configuration and capacity errors never become hangs.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import ray
from ray import tune

from fedrsu.grid import GridSpec, load_grid
from fedrsu.configtools import to_dict

from actors.resources import derive_resources
from actors.tracking import default_tracking_uri, prepare_experiment, start_parent_run
from actors.launch import node_cpus, num_client_actors
from actors.trial import SWEEP_KEY, fedrsu_trial

DEFAULT_OBJECT_STORE = 512 * 1024**2


@dataclass
class SweepResult:
    grid: GridSpec
    tracking_uri: str
    experiment_id: str
    parent_run_id: str
    num_trials: int
    errors: list[str]
    wall_s: float


def connect_ray(address: str | None, num_cpus: int | None, object_store_memory: int | None) -> bool:
    """Connect to ``address`` / ``RAY_ADDRESS`` or start a small local Ray; True if we started it."""
    if ray.is_initialized():
        return False
    if address or os.environ.get("RAY_ADDRESS"):
        ray.init(address=address or None, log_to_driver=True)
        return False
    ray.init(address="local", num_cpus=num_cpus, include_dashboard=False,
             object_store_memory=object_store_memory or DEFAULT_OBJECT_STORE)
    return True


def plan_resources(grid: GridSpec, cpus: list[float]) -> list[dict[str, Any]]:
    """Each trial's bundle list on this cluster (raises before anything starts if impossible)."""
    out = []
    for t in grid.trials():
        res = derive_resources(t.config, num_client_actors(t.config), cpus)
        out.append({"trial": t.name, "actors": res.num_clients + 1, "client_cpus": res.client_cpus,
                    "server_cpus": res.server_cpus, "total_cpus": res.total_cpus, "bundles": res.bundles})
    return out


def run_sweep(
    grid_path: str | Path,
    *,
    overrides: list[str] | tuple[str, ...] = (),
    address: str | None = None,
    tracking_uri: str | None = None,
    storage: str | Path | None = None,
    project_dir: str | Path | None = None,
    max_concurrent: int | None = None,
    num_cpus: int | None = None,
    object_store_memory: int | None = None,
    verbose: int = 1,
) -> SweepResult:
    t0 = time.perf_counter()
    grid = load_grid(grid_path, overrides)
    project = Path(project_dir or os.getcwd()).resolve()
    tracking_uri = tracking_uri or default_tracking_uri(project)
    storage_path = str(Path(storage).resolve()) if storage else str(project / "ray_results")
    os.environ.setdefault("TUNE_MAX_PENDING_TRIALS_PG", "4")
    started = connect_ray(address, num_cpus, object_store_memory)
    try:
        cpus = node_cpus()
        plan_resources(grid, cpus)
        exp_id = prepare_experiment(tracking_uri, grid.experiment, artifact_root=project / "mlartifacts")
        trials = grid.trials()
        parent = start_parent_run(tracking_uri, exp_id, f"sweep-{grid.name}-{time.strftime('%Y%m%d-%H%M%S')}",
                                  tags={"grid": grid.name, **grid.tags, "num_trials": str(len(trials))},
                                  params={"grid": grid.path, "overrides": list(overrides), "axes": grid.axes})
        sweep = {"axes": list(grid.axes), "base": grid.base, "grid": grid.name, "tracking_uri": tracking_uri,
                 "experiment_id": exp_id, "parent_run_id": parent, "node_cpus": cpus}

        def resources(tune_cfg: dict[str, Any]) -> tune.PlacementGroupFactory:
            from fedrsu.grid import trial_config

            cfg = trial_config(tune_cfg[SWEEP_KEY]["base"], {k: tune_cfg[k] for k in tune_cfg[SWEEP_KEY]["axes"]})
            res = derive_resources(cfg, num_client_actors(cfg), tune_cfg[SWEEP_KEY]["node_cpus"])
            return tune.PlacementGroupFactory(res.bundles, strategy="PACK")

        param_space = {k: tune.grid_search(v) for k, v in grid.axes.items()}
        param_space[SWEEP_KEY] = sweep
        tuner = tune.Tuner(
            tune.with_resources(fedrsu_trial, resources),
            param_space=param_space,
            tune_config=tune.TuneConfig(max_concurrent_trials=max_concurrent),
            run_config=tune.RunConfig(name=f"{grid.name}-{parent[:8]}", storage_path=storage_path, verbose=verbose),
        )
        results = tuner.fit()
        errors = [f"{r.path}: {r.error}" for r in results if r.error is not None]
        from mlflow.tracking import MlflowClient

        MlflowClient(tracking_uri).set_terminated(parent, status="FAILED" if errors else "FINISHED")
        return SweepResult(grid, tracking_uri, exp_id, parent, len(trials), errors, time.perf_counter() - t0)
    finally:
        if started:
            ray.shutdown()


def describe_dry_run(grid: GridSpec, cpus: list[float]) -> str:
    lines = [f"grid '{grid.name}' ({grid.path}): {len(grid.trials())} trials on nodes with CPUs {cpus}"]
    for t, r in zip(grid.trials(), plan_resources(grid, cpus)):
        lines.append(f"  [{t.index:3d}] {t.name:<50} actors={r['actors']:<3} client_cpus={r['client_cpus']:<5g} "
                     f"reserves {r['total_cpus']:g} CPU")
    return "\n".join(lines)


__all__ = ["run_sweep", "SweepResult", "describe_dry_run", "plan_resources", "connect_ray", "to_dict"]
