"""The Ray Tune side of a grid's ``search:`` section (:mod:`fedrsu.runs.search`): one Tune experiment per grid
point, so that a method's samples compete only with each other and each method gets its own best values.

Each point's experiment samples the dimensions that apply to it (``SEARCH_KEY`` in the trial's config; the trial
applies them to its config, :func:`actors.trial.fedrsu_trial`), with Tune's random or grid variant generator or
Optuna's TPE (``ray.tune.search.optuna``: its state is part of the Tune experiment, so ``--resume`` continues
the search), under ASHA, median stopping or population-based training over rounds (``time_attr``: the
``rounds_done`` every report carries). A point whose search finished is recorded in the sweep's state file and
skipped by ``--resume``; the interrupted one is restored. A trial a scheduler stops is closed in MLflow by
:class:`StoppedTrials` (FINISHED, tag ``fedrsu.stopped_early=<rounds>``).
"""
from __future__ import annotations

import math
from typing import Any

from ray import tune

from fedrsu.common import tracking_schema as S
from fedrsu.runs.search import Dimension, PointResult, SearchSpec

from actors.trial import SEARCH_KEY


def tune_dimension(d: Dimension, searcher: str) -> Any:
    """``d`` as a Tune search space entry (the grid searcher runs every choice)."""
    if d.kind == "choice":
        return tune.grid_search(list(d.args)) if searcher == "grid" else tune.choice(list(d.args))
    if d.kind == "uniform":
        return tune.uniform(*d.args)
    if d.kind == "loguniform":
        return tune.loguniform(*d.args)
    return tune.randint(d.args[0], d.args[1] + 1)  # both ends included


def search_space(dims: list[Dimension], searcher: str) -> dict[str, Any]:
    return {d.key: tune_dimension(d, searcher) for d in dims}


def make_searcher(spec: SearchSpec, point: int) -> Any:
    """Optuna's TPE (seeded per point) or None (Tune's variant generator: random or grid)."""
    if spec.searcher != "tpe":
        return None
    import optuna
    from ray.tune.search.optuna import OptunaSearch

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return OptunaSearch(sampler=optuna.samplers.TPESampler(seed=spec.seed + point))


def make_scheduler(spec: SearchSpec, rounds: int, dims: list[Dimension]) -> Any:
    s = spec.scheduler
    if s.type == "asha":
        return tune.schedulers.ASHAScheduler(time_attr=S.ROUNDS_DONE, max_t=rounds, grace_period=s.grace_period,
                                             reduction_factor=s.reduction_factor)
    if s.type == "median":
        return tune.schedulers.MedianStoppingRule(time_attr=S.ROUNDS_DONE, grace_period=s.grace_period,
                                                  min_samples_required=s.min_samples_required)
    if s.type == "pbt":
        return tune.schedulers.PopulationBasedTraining(
            time_attr=S.ROUNDS_DONE, perturbation_interval=s.perturbation_interval,
            hyperparam_mutations={SEARCH_KEY: {d.key: tune_dimension(d, "random") for d in dims}},
            quantile_fraction=s.quantile_fraction, resample_probability=s.resample_probability)
    return None


def point_result(label: str, results, spec: SearchSpec, rounds: int, stopped_ids: set[str]) -> PointResult:
    """A point's best trial (by its last reported metric among the trials that ran every round; all of them when
    none did), its values, and what the search ran; ``stopped_ids``: the trials a scheduler stopped."""
    out = PointResult(label, rounds_full=rounds * len(results))
    best = None
    sign = 1.0 if spec.mode == "min" else -1.0
    for r in results:
        m = r.metrics or {}
        done = int(m.get(S.ROUNDS_DONE, 0))
        out.trials += 1
        out.rounds_run += done
        out.stopped += int(m.get("trial_id") in stopped_ids)
        value = m.get(spec.metric)
        if r.error is not None or value is None or not math.isfinite(float(value)):
            continue
        key = (0 if m.get(S.RUN_DONE) else 1, sign * float(value))
        if best is None or key < best[0]:
            best = (key, r)
    if best is not None:
        r = best[1]
        out.best = dict((r.config or {}).get(SEARCH_KEY, {}))
        out.best_metric = float(r.metrics[spec.metric])
    return out


class StoppedTrials(tune.Callback):
    """Closes the MLflow run of a trial a scheduler stopped (its process is torn down mid-run): FINISHED, with the
    tag ``fedrsu.stopped_early`` = the rounds it ran; a trial that ran every round and whose run is still RUNNING
    (stopped at its last report before its teardown) FINISHED, untagged."""

    def __init__(self, tracking_uri: str, experiment_id: str, parent_run_id: str):
        self.uri, self.experiment_id, self.parent = tracking_uri, experiment_id, parent_run_id

    def on_trial_complete(self, iteration, trials, trial, **info):
        from actors.trial import existing_run_id
        from mlflow.tracking import MlflowClient

        result = trial.last_result or {}
        run_id = existing_run_id(self.uri, self.experiment_id, self.parent, trial.trial_id)
        if run_id is None:
            return
        client = MlflowClient(self.uri)
        if result.get(S.RUN_DONE):  # it ran (and logged) every round; a scheduler's stop at that last report may end
            # its process before its teardown closed the run (ASHA at max_t): FINISHED, not left RUNNING
            if client.get_run(run_id).info.status == "RUNNING":
                client.set_terminated(run_id, status="FINISHED")
            return
        client.set_tag(run_id, S.TAG_STOPPED_EARLY, str(int(result.get(S.ROUNDS_DONE, 0))))
        for key in client.get_run(run_id).data.tags.keys() & {S.TAG_ERROR, S.TAG_ERROR_DETERMINISTIC}:
            client.delete_tag(run_id, key)  # what its process met while Tune tore it down is no failure
        client.set_terminated(run_id, status="FINISHED")


def summary_metrics(points: list[PointResult]) -> dict[str, float]:
    """The parent run's search summary: trials, rounds run against the full grid's, stopped trials."""
    run, full = sum(p.rounds_run for p in points), sum(p.rounds_full for p in points)
    return {S.SEARCH_TRIALS: float(sum(p.trials for p in points)), S.SEARCH_ROUNDS_RUN: float(run),
            S.SEARCH_ROUNDS_FULL: float(full), S.SEARCH_ROUNDS_SAVED: 1.0 - run / full if full else 0.0,
            S.SEARCH_STOPPED: float(sum(p.stopped for p in points))}


def points_table(points: list[PointResult], metric: str) -> list[dict[str, Any]]:
    return [{"point": p.point, metric: p.best_metric, **{f"best {k}": v for k, v in p.best.items()},
             "trials": p.trials, "stopped": p.stopped, "rounds run": p.rounds_run, "rounds full": p.rounds_full}
            for p in points]


