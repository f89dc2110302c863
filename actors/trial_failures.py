"""A failed trial on the sweep's console: one line with its reason and where the rest is.

``name: ClientFailuresError: after round 1: ... (MLflow run <id>; traceback: <trial dir>/error.txt)``: the
reason is :func:`actors.trial.failure_of`'s (the user error behind Ray's wrapping, in one line), the run is the
trial's MLflow child run (found by its ``fedrsu.trial_id`` tag, which ends the trial's Tune directory name), and
``error.txt`` is Tune's record of every failed attempt with its traceback. ``--verbose`` also prints Tune's
tracebacks as they happen (:func:`actors.sweep_driver.console` drops them otherwise).
"""
from __future__ import annotations

from pathlib import PurePosixPath
from typing import Any, Iterable

from fedrsu.common import tracking_schema as S

from actors.trial import DeterministicTrialError, _cause, failure_of

ERROR_FILE = "error.txt"  # Tune's (ray.tune.result.EXPR_ERROR_FILE): every failed attempt's traceback


def _trial_runs(tracking_uri: str, experiment_id: str, parent_run_id: str) -> dict[str, tuple[str, str]]:
    """``trial_id -> (run id, trial name)`` of the parent's child runs; empty when the store cannot be read."""
    try:
        from mlflow.tracking import MlflowClient

        runs = MlflowClient(tracking_uri).search_runs([experiment_id], S.tag_filter(S.TAG_PARENT_RUN, parent_run_id),
                                                       max_results=50_000)
    except Exception:  # noqa: BLE001 - the line then names the trial directory only
        return {}
    return {r.data.tags[S.TAG_TRIAL_ID]: (r.info.run_id, r.data.tags.get(S.TAG_TRIAL, r.info.run_name or ""))
            for r in runs if S.TAG_TRIAL_ID in r.data.tags}


def failure_line(result: Any, runs: dict[str, tuple[str, str]]) -> str:
    """One line for the failed Tune ``result`` (``runs``: :func:`_trial_runs`)."""
    path = str(result.path)
    base = PurePosixPath(path).name
    trial_id = max((t for t in runs if base.endswith(t)), key=len, default=None)
    run_id, name = runs[trial_id] if trial_id is not None else (None, base)
    cause = _cause(result.error)
    reason = str(cause) if isinstance(cause, DeterministicTrialError) else failure_of(result.error)[0]  # its message is the reason
    where = ([f"MLflow run {run_id}"] if run_id else []) + [f"traceback: {path.rstrip('/')}/{ERROR_FILE}"]
    return f"{name or base}: {' '.join(reason.split())} ({'; '.join(where)})"


def failure_lines(results: Iterable[Any], tracking_uri: str, experiment_id: str, parent_run_id: str) -> list[str]:
    """The line of every failed result, in order."""
    failed = [r for r in results if r.error is not None]
    if not failed:
        return []
    runs = _trial_runs(tracking_uri, experiment_id, parent_run_id)
    return [failure_line(r, runs) for r in failed]
