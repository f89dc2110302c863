"""Closing an interrupted sweep's parent run (``actors.tracking.close_parent_run``) in a real SQLite MLflow store: the
child runs still RUNNING (a trial whose process Tune ended before its teardown closed the run) end KILLED with an end
time; FINISHED and FAILED children, and the runs of another sweep, are left as they are."""
from __future__ import annotations

import pytest
from mlflow.tracking import MlflowClient

from fedrsu.common import tracking_schema as S

from actors.tracking import TrialRun, close_parent_run, prepare_experiment, start_parent_run


@pytest.fixture
def store(tmp_path):
    uri = f"sqlite:///{tmp_path.resolve()}/mlflow.db"
    return uri, prepare_experiment(uri, "fedrsu-interrupted", tmp_path / "artifacts")


def _sweep(uri: str, exp: str, name: str, statuses: list[str | None]) -> tuple[str, list[str]]:
    """A parent run and one child per status (None: left RUNNING, as a trial ended before its teardown)."""
    parent = start_parent_run(uri, exp, name, {}, {})
    kids = []
    for i, status in enumerate(statuses):
        run = TrialRun(uri, exp, parent, f"{name}-{i}", {S.TAG_TRIAL_ID: f"{name}_{i}"}, {"i": i})
        if status is not None:
            run.finish(status)
        kids.append(run.run_id)
    return parent, kids


def test_an_interrupted_parent_ends_its_running_children_killed_and_leaves_the_settled_ones(store):
    uri, exp = store
    client = MlflowClient(uri)
    parent, (running, finished, failed) = _sweep(uri, exp, "cut", [None, "FINISHED", "FAILED"])
    other, (elsewhere,) = _sweep(uri, exp, "other", [None])
    settled = {r: client.get_run(r).info for r in (finished, failed)}
    assert client.get_run(running).info.status == "RUNNING" and client.get_run(running).info.end_time is None

    assert close_parent_run(uri, parent, "KILLED") == [running]
    assert client.get_run(parent).info.status == "KILLED"
    swept = client.get_run(running).info
    assert swept.status == "KILLED" and swept.end_time is not None and swept.end_time >= swept.start_time
    for run_id, before in settled.items():  # untouched: same status, same end time
        after = client.get_run(run_id).info
        assert (after.status, after.end_time) == (before.status, before.end_time)
    assert client.get_run(elsewhere).info.status == "RUNNING" and client.get_run(other).info.status == "RUNNING"


def test_a_parent_closed_finished_or_failed_leaves_its_children_alone(store):
    uri, exp = store
    client = MlflowClient(uri)
    for status in ("FINISHED", "FAILED"):
        parent, (running,) = _sweep(uri, exp, status.lower(), [None])
        assert close_parent_run(uri, parent, status) == []
        assert client.get_run(parent).info.status == status and client.get_run(running).info.status == "RUNNING"


def test_a_running_child_a_scheduler_stopped_ends_finished(store):
    """As a trial's own teardown ends it (``TrialRun.finish``): a scheduler's stop is no interruption."""
    uri, exp = store
    client = MlflowClient(uri)
    parent, (stopped, cut) = _sweep(uri, exp, "asha", [None, None])
    client.set_tag(stopped, S.TAG_STOPPED_EARLY, "1")
    assert sorted(close_parent_run(uri, parent, "KILLED")) == sorted([stopped, cut])
    assert (client.get_run(stopped).info.status, client.get_run(cut).info.status) == ("FINISHED", "KILLED")


def test_ctrl_c_outside_tune_closes_the_parent_and_its_running_children_killed(store):
    """The driver's other way out: a KeyboardInterrupt that escapes the sweep (``sweep_driver._close_parent``)."""
    from actors.sweep_driver import _close_parent

    uri, exp = store
    client = MlflowClient(uri)
    parent, (running, finished) = _sweep(uri, exp, "ctrl-c", [None, "FINISHED"])
    _close_parent(uri, parent, "KILLED", KeyboardInterrupt())
    run = client.get_run(parent)
    assert run.info.status == "KILLED" and run.data.tags[S.TAG_ERROR] == "KeyboardInterrupt: "
    assert (client.get_run(running).info.status, client.get_run(finished).info.status) == ("KILLED", "FINISHED")
