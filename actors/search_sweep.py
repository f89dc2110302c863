"""A sweep whose grid has a ``search:`` section: one Tune search per grid point, then (``then:`` or
``--then-seeds``) each point's best configuration rerun with fresh seeds and every round.

Every trial is a child run of the sweep's MLflow parent (search trials tagged ``fedrsu.phase=search`` with their
grid point and sampled values; reruns ``fedrsu.phase=then`` with the values chosen); the parent keeps the
search's summary (best values and metric per point, trials run, rounds run against the full grid's, stopped
trials: ``search/*`` metrics and ``search_summary.json``). A point whose search finished is in the sweep's state
file, so ``--resume`` skips it; the point in progress is restored from its Tune experiment (its searcher too).
"""
from __future__ import annotations

import dataclasses
import json
import time
from typing import Any

from ray import tune
from ray.tune.logger import JsonLoggerCallback

from fedrsu.common import tracking_schema as S
from fedrsu.runs.search import PointResult

from actors.progress import SweepProgress
from actors.search import StoppedTrials, make_scheduler, make_searcher, point_result, points_table, search_space, summary_metrics
from actors.tracking import close_parent_run
from actors.trial_failures import failure_lines
from actors.sweep_driver import (INDEX_KEY, ResolvedSweep, SweepOptions, SweepResult, SweepState, _new_tuner, _run_config,
                                 _trainable, shared_settings)
from actors.trial import SEARCH_KEY, SWEEP_KEY, TRIAL_KEY, NoRetryOnDeterministicErrors, PlannedTrial, fedrsu_trial


def _restore(sweep: ResolvedSweep, name: str, trainable: Any) -> tune.Tuner | None:
    path = sweep.storage.child(name)
    if not path.child("tuner.pkl").exists():
        return None
    return tune.Tuner.restore(path.path, trainable, resume_unfinished=True, resume_errored=True,
                              restart_errored=False, storage_filesystem=sweep.storage.fs)


def _search_trial(config: dict[str, Any], planned: PlannedTrial, shared: dict[str, Any]) -> None:
    """A search trial: the point's planned trial and the sweep's ids come as parameters (kept out of the search
    space, which a searcher owns and rebuilds on restore), the sampled values in the config."""
    fedrsu_trial({**config, SWEEP_KEY: shared, TRIAL_KEY: planned})


def _point_trainable(planned: PlannedTrial, shared: dict[str, Any]) -> Any:
    res = planned.resources
    return tune.with_resources(tune.with_parameters(_search_trial, planned=planned, shared=shared),
                               tune.PlacementGroupFactory(res.bundles, strategy=res.strategy))


def _point_tuner(sweep: ResolvedSweep, state: SweepState, opts: SweepOptions, i: int, trial, res) -> tune.Tuner:
    """Grid point ``i``'s search: ``num_samples`` trials of its dimensions under the searcher and scheduler."""
    spec, grid = sweep.grid.search, sweep.grid
    name = f"{sweep.name}-p{i:03d}"
    dims, rounds = spec.dims_for(trial.axes), trial.config.fl.rounds
    cfg = trial.config.with_overrides({"runtime.checkpoint_every": 1}) if spec.scheduler.type == "pbt" else trial.config
    planned = PlannedTrial(cfg, res, tags={S.TAG_PHASE: S.PHASE_SEARCH, S.TAG_POINT: trial.name})
    trainable = _point_trainable(planned, shared_settings(sweep, state))
    restored = _restore(sweep, name, trainable)
    if restored is not None:
        return restored
    progress = SweepProgress(f"{grid.name} [{i}] {trial.name}", [trial.name] * spec.trials_per_point(trial.axes), [rounds],
                             INDEX_KEY, interval_s=opts.progress_interval_s, actors=[res.num_clients + 1])
    callbacks = [progress, NoRetryOnDeterministicErrors(), StoppedTrials(sweep.tracking_uri, state.experiment_id,
                                                                         state.parent_run_id), JsonLoggerCallback()]
    prefix = f"{grid.name}-{i:03d}-{trial.name}"
    return tune.Tuner(
        trainable,
        param_space={INDEX_KEY: 0, SEARCH_KEY: search_space(dims, spec.searcher)},
        tune_config=tune.TuneConfig(
            metric=spec.metric, mode=spec.mode, num_samples=spec.num_samples, search_alg=make_searcher(spec, i),
            scheduler=make_scheduler(spec, rounds, dims), max_concurrent_trials=opts.max_concurrent,
            trial_name_creator=lambda t: f"{prefix}-{t.trial_id.split('_')[-1]}",
            trial_dirname_creator=lambda t: t.trial_id, reuse_actors=spec.scheduler.type != "pbt"),
        run_config=_run_config(name, sweep.storage, callbacks, opts.max_failures, opts.verbose),
    )


def _stopped_ids(sweep: ResolvedSweep, state: SweepState, point: str) -> set[str]:
    """The trials of ``point`` a scheduler stopped (their runs' tag, set by :class:`~actors.search.StoppedTrials`)."""
    from mlflow.tracking import MlflowClient

    runs = MlflowClient(sweep.tracking_uri).search_runs(
        [state.experiment_id], f"{S.tag_filter(S.TAG_PARENT_RUN, state.parent_run_id)} and {S.tag_filter(S.TAG_POINT, point)}")
    return {r.data.tags.get(S.TAG_TRIAL_ID) for r in runs if S.TAG_STOPPED_EARLY in r.data.tags}


def _search_points(sweep: ResolvedSweep, state: SweepState, resources, opts: SweepOptions,
                   errors: list[str]) -> tuple[dict[str, PointResult], bool]:
    """Search every grid point not searched yet; the points' results and whether the sweep was interrupted."""
    spec = sweep.grid.search
    done = {p["point"]: PointResult(**p) for p in state.points}
    for i, (trial, res) in enumerate(zip(sweep.grid.trials(), resources)):
        if trial.name in done:
            continue
        results = list(_point_tuner(sweep, state, opts, i, trial, res).fit())
        errors += failure_lines(results, sweep.tracking_uri, state.experiment_id, state.parent_run_id)
        stopped = _stopped_ids(sweep, state, trial.name)
        point = point_result(trial.name, results, spec, trial.config.fl.rounds, stopped)
        settled = [r for r in results if r.error is not None or (r.metrics or {}).get(S.RUN_DONE)
                   or (r.metrics or {}).get("trial_id") in stopped]
        if len(settled) < spec.trials_per_point(trial.axes):  # Ctrl+C: trials not run, or stopped by no scheduler
            return done, True
        done[trial.name] = point
        state.points.append(dataclasses.asdict(point))
        state.save(sweep.exp_dir)
    return done, False


def _then(sweep: ResolvedSweep, state: SweepState, resources, opts: SweepOptions, seeds: tuple[int, ...],
          points: dict[str, PointResult], errors: list[str]) -> tuple[int, int, bool]:
    """Each point's best configuration with every seed, every round: (trials, finished, interrupted)."""
    labels, axes, planned = [], [], []
    for trial, res in zip(sweep.grid.trials(), resources):
        best = points[trial.name].best
        for seed in seeds:
            labels.append(f"{trial.name}_seed={seed}")
            axes.append({**trial.axes, "seed": seed})
            planned.append(PlannedTrial(trial.config.with_overrides({**best, "seed": seed}), res,
                                        tags={S.TAG_PHASE: S.PHASE_THEN, S.TAG_POINT: trial.name,
                                              S.TAG_TUNED: json.dumps(best, sort_keys=True)}))
    name = f"{sweep.name}-then"
    tuner = _restore(sweep, name, _trainable()) or _new_tuner(
        f"{sweep.grid.name}-then", labels, axes, planned, shared_settings(sweep, state), name, sweep.storage, opts.max_concurrent,
        opts.max_failures, [SweepProgress(f"{sweep.grid.name} then", labels, [p.config.fl.rounds for p in planned], INDEX_KEY,
                                          interval_s=opts.progress_interval_s), NoRetryOnDeterministicErrors(),
                            JsonLoggerCallback()], opts.verbose)
    results = tuner.fit()
    errors += failure_lines(results, sweep.tracking_uri, state.experiment_id, state.parent_run_id)
    finished = sum(1 for r in results if r.error is None and (r.metrics or {}).get(S.RUN_DONE))
    return len(planned), finished, finished + sum(1 for r in results if r.error is not None) < len(planned)


def search_sweep(sweep: ResolvedSweep, state: SweepState, resources, opts: SweepOptions, t0: float) -> SweepResult:
    """Run the sweep's searches (and reruns); log the summary on the parent run and close it."""
    from mlflow.tracking import MlflowClient

    errors: list[str] = []
    points, interrupted = _search_points(sweep, state, resources, opts, errors)
    seeds = tuple(opts.then_seeds if opts.then_seeds is not None else sweep.grid.search.then_seeds)
    then_trials = then_finished = 0
    if not interrupted and seeds and len(points) == len(sweep.grid.trials()):
        then_trials, then_finished, interrupted = _then(sweep, state, resources, opts, seeds, points, errors)
    client = MlflowClient(sweep.tracking_uri)
    parent = state.parent_run_id
    found = list(points.values())
    for key, value in summary_metrics(found).items():
        client.log_metric(parent, key, value)
    client.log_dict(parent, {"metric": sweep.grid.search.metric, "mode": sweep.grid.search.mode,
                             "points": points_table(found, sweep.grid.search.metric)}, S.SEARCH_SUMMARY)
    close_parent_run(sweep.tracking_uri, parent, "KILLED" if interrupted else ("FAILED" if errors else "FINISHED"))
    searched = sum(p.trials for p in found)
    return SweepResult(sweep.grid, sweep.tracking_uri, state.experiment_id, parent, searched + then_trials, errors,
                       time.perf_counter() - t0, sweep.exp_dir.uri, interrupted, searched + then_finished)
