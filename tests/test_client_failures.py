"""A client that keeps failing fails its run, with its reason: the rule (fedrsu.fl.round.ClientFailures), the
round loop and the experiment (its tally survives a restore), and real Tune trials tracked in MLflow (the
trial ends FAILED with the reason in its run, the comparison table and the failure tables; a client
failing 1 of 3 rounds does not fail it; a deterministic error is not retried)."""
import dataclasses
import math

import numpy as np
import pytest

from fedrsu.common import tracking_schema as S
from fedrsu.fl.algorithms import build_algorithm
from fedrsu.config import ConfigError, TrainConfig
from fedrsu.fl.execution import InProcessExecutor
from fedrsu.fl.experiment import Experiment
from fedrsu.sceneflow.model import initial_model
from fedrsu.fl.client import FLClient
from fedrsu.fl.quadratic import QuadraticModel, QuadraticTask
from fedrsu.fl.round import AllClientsFailed, ClientFailures, ClientFailuresError, ServerState, run_round
from fedrsu.fl.server_opt import ServerOptimizer
from fedrsu.common import params as P
from fedrsu.fl.wire import ClientFailure, FailureCause

from conftest import tiny_config, tiny_config_dict

FAST, SLOW = "dair_v2x/yizhuang02", "ips300/PC1"
ERROR = "AttributeError: 'NoneType' object has no attribute 'num_samples'"
DIED = "actor died: The actor died unexpectedly before finishing this task."
LATE = "late: no update within the 6 s round deadline (cancelled)"


def tally(rounds: int, share: float, failed_in: dict[str, list[int]], reason: str = ERROR, asked=("a", "b"),
          cause: FailureCause = FailureCause.ERROR):
    """Feed ``rounds`` rounds in which every client of ``asked`` trains and fails (with ``cause``) in its rounds of
    ``failed_in``; returns the tally and the round whose check raised (None if none did)."""
    t = ClientFailures(share, rounds)
    for r in range(rounds):
        failed = [c for c, rs in failed_in.items() if r in rs]
        t.add(r, list(asked), {c: reason for c in failed}, {c: cause.value for c in failed})
        try:
            t.check(r)
        except ClientFailuresError as err:
            return t, r, err
    return t, None, None


# --------------------------------------------------------------------------- the rule
def test_a_client_failing_every_round_fails_the_run_in_its_second_round():
    t, at, err = tally(10, 0.5, {"b": list(range(10))})
    assert at == 1 and err.deterministic and err.failures is t
    assert str(err).startswith("after round 1: client 'b' failed 2 of the 2 rounds it was asked to train "
                               f"(rounds 0, 1; every round it was asked); last reason (round 1): {ERROR}")
    assert "fl.max_client_failure_share" in str(err)


@pytest.mark.parametrize("bad_round", [0, 1, 2])
def test_one_failed_round_in_three_passes_at_share_one_half(bad_round):
    t, at, _ = tally(3, 0.5, {"b": [bad_round]})
    assert at is None
    assert t.rows()[1] == {"client": "b", "asked": 3, "failed": 1, "late": 0, "failed_rounds": [bad_round],
                           "last_round": bad_round, "last_reason": ERROR}


@pytest.mark.parametrize("bad_rounds, at", [([0, 2], 2), ([1, 2], 2), ([0, 1], 1)])
def test_two_failed_rounds_in_three_fail_at_share_one_half_as_soon_as_certain(bad_rounds, at):
    assert tally(3, 0.5, {"b": bad_rounds})[1] == at


def test_the_share_is_decided_as_soon_as_no_later_round_can_save_it():
    # 10 rounds, share 0.2: more than 2 failures fail the run, in the round of the 3rd failure
    t, at, err = tally(10, 0.2, {"b": [1, 4, 6]})
    assert at == 6 and "failed 3 of the 7 rounds" in str(err) and "more than fl.max_client_failure_share=0.2" in str(err)
    assert tally(10, 0.2, {"b": [1, 4]})[1] is None


def test_share_zero_allows_no_failure_share_one_only_all_rounds():
    assert tally(3, 0.0, {"b": [2]})[1] == 2
    assert tally(3, 1.0, {"b": [0, 2]})[1] is None
    assert tally(3, 1.0, {"b": [0, 1, 2]})[1] == 1


def test_a_one_round_run_fails_when_a_client_failed_its_only_round():
    t, at, err = tally(1, 0.5, {"b": [0]})
    assert at == 0 and "failed 1 of the 1 rounds" in str(err)


def test_runtime_faults_count_but_are_not_deterministic_deadline_misses_do_not_count():
    _, at, err = tally(5, 0.5, {"b": [0, 1]}, reason=DIED, cause=FailureCause.FAULT)
    assert at == 1 and not err.deterministic and DIED in str(err)
    t, at, _ = tally(4, 0.5, {"b": [0, 1, 2, 3]}, reason=LATE, cause=FailureCause.LATE)
    assert at is None and t.rows()[1]["late"] == 4 and t.rows()[1]["failed"] == 0


def test_clients_not_asked_to_train_are_not_counted_and_every_drop_is_tabled():
    t = ClientFailures(0.5, 3)
    t.add(0, ["a", "b"], {"b": ERROR, "c": "unavailable in round 0"}, {"b": S.CAUSE_ERROR, "c": S.CAUSE_NOT_TRAINED})
    t.add(1, ["a", "c"], {"c": LATE}, {"c": S.CAUSE_LATE})
    t.check(1)  # b failed 1 of 1 with a round left, c was late: nothing yet
    assert [r["client"] for r in t.rows()] == ["a", "b", "c"] and t.rows()[2]["asked"] == 1
    assert t.drop_rows() == [{"round": 0, "client": "b", "cause": S.CAUSE_ERROR, "reason": ERROR},
                             {"round": 0, "client": "c", "cause": S.CAUSE_NOT_TRAINED, "reason": "unavailable in round 0"},
                             {"round": 1, "client": "c", "cause": S.CAUSE_LATE, "reason": LATE}]
    tables = t.tables()
    assert S.read_dropped_table(tables[S.DROPPED_TABLE]) == t.drop_rows()
    back = S.read_client_failures(tables[S.CLIENT_FAILURES_TABLE])
    assert back["b"] == {"asked": 1, "failed": 1, "late": 0, "failed_rounds": [0], "last_round": 0, "last_reason": ERROR}
    assert back["a"]["last_round"] is None and back["a"]["failed_rounds"] == []


def test_the_error_survives_pickling_with_its_tally():
    import pickle

    _, _, err = tally(2, 0.5, {"b": [0, 1]})
    back = pickle.loads(pickle.dumps(err))
    assert str(back) == str(err) and back.deterministic and back.failures.rows() == err.failures.rows()


def test_the_share_is_a_config_key_in_zero_one():
    assert tiny_config().fl.max_client_failure_share == 0.5
    assert tiny_config(fl={"max_client_failure_share": 1}).fl.max_client_failure_share == 1.0
    for bad in (1.5, -0.1, math.nan):
        with pytest.raises(ConfigError, match="fl.max_client_failure_share"):
            tiny_config(fl={"max_client_failure_share": bad})


# --------------------------------------------------------------------------- the round loop and the experiment
class CatchingExecutor(InProcessExecutor):
    """The in-process executor with the Ray executor's contract: a client whose work raises is a ClientFailure."""

    def fit(self, round_idx, client_ids, distribution, max_steps):
        out = {}
        for cid in client_ids:
            try:
                out.update(super().fit(round_idx, [cid], distribution, max_steps))
            except Exception as exc:  # noqa: BLE001 - what RayExecutor does with a task error
                out[cid] = ClientFailure(cid, f"{type(exc).__name__}: {exc}")
        return out


def test_run_round_stops_before_the_round_changes_anything_when_a_client_without_data_fails_again():
    algorithm = build_algorithm("fedavg")
    train = TrainConfig(lr=0.1, optimizer="sgd")
    tasks = {"a": QuadraticTask(np.ones(2), np.ones(2)), "b": None}  # b holds no training data
    clients = {c: FLClient(c, QuadraticModel(2), t, algorithm, train) for c, t in tasks.items()}
    params = P.get_params(QuadraticModel(2))
    state = ServerState(params=params, optimizer=ServerOptimizer(algorithm.server_opt, params, {"body.w", "head.w"}))
    executor, failures = CatchingExecutor(clients), ClientFailures(0.5, 5)
    first = run_round(state, algorithm, executor, ["a", "b"], seed=0, participation=1.0, failures=failures)
    assert first.arrived == ["a"] and first.failed == {"b": first.dropped["b"]} and "NoneType" in first.dropped["b"]
    before = {k: v.copy() for k, v in state.params.items()}
    with pytest.raises(ClientFailuresError, match=r"after round 1: client 'b' failed 2 of the 2 rounds") as err:
        run_round(state, algorithm, executor, ["a", "b"], seed=0, participation=1.0, failures=failures)
    assert first.dropped["b"] in str(err.value) and err.value.deterministic
    assert state.round == 1 and all(np.array_equal(before[k], v) for k, v in state.params.items())


def test_a_round_where_every_client_raises_is_a_deterministic_all_clients_failure():
    algorithm = build_algorithm("fedavg")
    clients = {c: FLClient(c, QuadraticModel(2), None, algorithm, TrainConfig()) for c in ("a", "b")}
    params = P.get_params(QuadraticModel(2))
    state = ServerState(params=params, optimizer=ServerOptimizer(algorithm.server_opt, params, {"body.w"}))
    with pytest.raises(AllClientsFailed, match="round 0: every client asked to train failed") as err:
        run_round(state, algorithm, CatchingExecutor(clients), ["a", "b"], seed=0, participation=1.0,
                  failures=ClientFailures(0.5, 3))
    assert err.value.deterministic


def small_dict(**sections):
    base = {"data": {"clients": [FAST, SLOW], "unseen_clients": [], "num_points": 64},
            "train": {"max_local_steps": 2, "batch_size": 2}, "eval": {"max_pairs": 1, "batch_size": 1}}
    for k, v in sections.items():
        base[k] = {**base.get(k, {}), **v}
    return tiny_config_dict(**base)


def without_training_data(client_id):
    """An executor factory: every RSU client in this process, ``client_id`` holding no training pair."""
    from fedrsu.rsu.client import RSUClient

    def factory(plan, cfg):
        algorithm = build_algorithm(cfg.fl.algorithm, cfg.fl.hparams)
        specs = [dataclasses.replace(s, train_sources=()) if s.client_id == client_id else s for s in plan.specs]
        return CatchingExecutor({s.client_id: RSUClient(s, cfg, algorithm) for s in specs})

    return factory


def test_an_experiment_fails_on_its_failing_client_and_the_tally_survives_a_restore():
    from fedrsu.config import config_from_dict

    cfg = config_from_dict(small_dict(fl={"rounds": 4}))
    exp = Experiment(cfg, without_training_data(SLOW), initial_model)
    m = exp.step()
    reason = exp.last_record.dropped[SLOW]
    assert m[S.PARTICIPATION_FAILED] == 1 and m[S.PARTICIPANTS]["dropped"] == {SLOW: reason}
    assert sorted(m[S.PARTICIPANTS]["asked"]) == sorted([FAST, SLOW])
    ckpt = exp.checkpoint()
    resumed = Experiment(cfg, without_training_data(SLOW), initial_model)
    resumed.restore(ckpt)
    assert resumed.failures.rows() == exp.failures.rows() and "failures" in ckpt
    old_format = {k: v for k, v in ckpt.items() if k != "failures"}  # a checkpoint of format 3 has no tally
    again = Experiment(cfg, without_training_data(SLOW), initial_model)
    again.restore({**old_format, "format": 3})
    assert [r["failed"] for r in again.failures.rows()] == [r["failed"] for r in exp.failures.rows()]
    with pytest.raises(ClientFailuresError, match=rf"client '{SLOW}' failed 2 of the 2 rounds .*rounds 0, 1") as err:
        resumed.step()
    assert reason in str(err.value) and err.value.deterministic
    assert resumed.state.round == 1 and len(resumed.history) == 1  # the failed round left no trace in the state


# --------------------------------------------------------------------------- real Tune trials, tracked in MLflow
def planned(cfg_dict):
    from actors.launch import node_cpus, trial_resources
    from actors.trial import PlannedTrial
    from fedrsu.runs.grid import trial_config

    cfg = trial_config(cfg_dict, {})
    return PlannedTrial(cfg, trial_resources(cfg, node_cpus()))


def run_trials(tmp_path, trials: dict, max_failures: int, callbacks=()):
    """``trials``: name -> PlannedTrial, run as one Tune experiment under one MLflow parent run."""
    from ray import tune

    from actors.tracking import prepare_experiment, start_parent_run
    from actors.trial import SWEEP_KEY, TRIAL_KEY, fedrsu_trial

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    exp_id = prepare_experiment(uri, "failures", artifact_root=tmp_path / "artifacts")
    parent = start_parent_run(uri, exp_id, "sweep-failures", tags={}, params={})
    names = list(trials)
    trainable = tune.with_resources(fedrsu_trial, lambda spec: tune.PlacementGroupFactory(
        spec[TRIAL_KEY].resources.bundles, strategy=spec[TRIAL_KEY].resources.strategy))
    tuner = tune.Tuner(
        trainable,
        param_space={SWEEP_KEY: {"grid": "failures", "tracking_uri": uri, "experiment_id": exp_id, "parent_run_id": parent},
                     "i": tune.grid_search(list(range(len(names)))),
                     TRIAL_KEY: tune.sample_from(lambda spec: trials[names[spec.config["i"]]])},
        tune_config=tune.TuneConfig(trial_name_creator=lambda t: names[t.config["i"]],
                                    trial_dirname_creator=lambda t: f"{t.config['i']}_{t.trial_id}"),
        run_config=tune.RunConfig(name="failures", storage_path=str(tmp_path / "results"), verbose=0,
                                  callbacks=list(callbacks), failure_config=tune.FailureConfig(max_failures=max_failures)),
    )
    results = {names[r.config["i"]]: r for r in tuner.fit()}
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    runs = {r.data.tags[S.TAG_TRIAL]: r for r in client.search_runs([exp_id], S.tag_filter(S.TAG_PARENT_RUN, parent))}
    return results, runs, client, uri, parent


@pytest.mark.slow
def test_a_trial_whose_client_fails_every_round_fails_with_its_reason_one_failure_in_three_does_not(ray_local, tmp_path,
                                                                                                     capsys):
    from actors.progress import SweepProgress
    from dashboards import store
    from dashboards.tables import COLUMNS, comparison_table

    both = {"client_cpus": 0.4}  # the two trials run at once
    trials = {"always": planned(small_dict(fl={"rounds": 3}, runtime={**both, "inject": {"crash": {SLOW: [0, 1, 2]}}})),
              "once": planned(small_dict(fl={"rounds": 3}, runtime={**both, "inject": {"crash": {SLOW: [1]}}}))}
    progress = SweepProgress("failures", list(trials), [3, 3], "i", interval_s=600)
    results, runs, client, uri, parent = run_trials(tmp_path, trials, max_failures=0, callbacks=[progress])
    assert (f"FAILED  [0] always: ClientFailuresError: after round 1: client '{SLOW}' failed 2 of the 2 rounds"
            in capsys.readouterr().out)  # the sweep's progress says why

    # the trial whose client failed rounds 0 and 1: ERROR in Tune, FAILED in MLflow, the reason in both
    err = results["always"].error
    assert err is not None and f"client '{SLOW}' failed 2 of the 2 rounds it was asked to train (rounds 0, 1" in str(err)
    run = runs["always"]
    why = run.data.tags[S.TAG_ERROR]
    assert run.info.status == "FAILED" and run.data.tags[S.TAG_ERROR_DETERMINISTIC] == "false"  # a dying actor may not die again
    assert why.startswith("ClientFailuresError: after round 1: ") and SLOW in why and "actor died" in why
    rows = store.client_failures(client, run.info.run_id)
    assert rows[SLOW]["asked"] == 2 and rows[SLOW]["failed_rounds"] == [0, 1] and "actor died" in rows[SLOW]["last_reason"]
    assert rows[FAST]["failed"] == 0
    drops = store.dropped_clients(client, run.info.run_id)
    assert [(d["round"], d["client"], d["cause"]) for d in drops] == [(0, SLOW, S.CAUSE_FAULT), (1, SLOW, S.CAUSE_FAULT)]

    # the trial whose client failed 1 of its 3 rounds: finished, its drop in the tables
    assert results["once"].error is None and results["once"].metrics["round"] == 2
    run = runs["once"]
    assert run.info.status == "FINISHED" and S.TAG_ERROR not in run.data.tags
    rows = store.client_failures(client, run.info.run_id)
    assert (rows[SLOW]["asked"], rows[SLOW]["failed"], rows[SLOW]["failed_rounds"]) == (3, 1, [1])
    assert [(d["round"], d["client"]) for d in store.dropped_clients(client, run.info.run_id)] == [(1, SLOW)]

    table = comparison_table(uri, parent).splitlines()
    assert "FINISHED" in table[2] and "seen epe3d" in table[0]  # the finished trial first, with its results
    assert table[3].split()[3:] == ["-"] * len(COLUMNS) + ["FAILED", "[1]"]  # the failed one: no results, a note
    assert table[4].startswith("zero flow") and table[4].rstrip().endswith("reference")  # from the finished trial
    assert table[5].startswith(f"[1] always: ClientFailuresError: after round 1: client '{SLOW}' failed 2 of the 2 rounds")


@pytest.mark.slow
def test_a_deterministic_failure_is_not_retried(ray_local, tmp_path):
    """Clients whose data cannot load: the server actor cannot start; with max_failures=1 the trial runs once."""
    from pathlib import Path

    from actors.trial import DeterministicTrialError, NoRetryOnDeterministicErrors

    (tmp_path / "none").mkdir()  # no shard in it
    trials = {"nodata": planned(small_dict(data={"source": "shards", "shard_dir": str(tmp_path / "none")}, fl={"rounds": 2}))}
    results, runs, _, uri, parent = run_trials(tmp_path, trials, max_failures=1, callbacks=[NoRetryOnDeterministicErrors()])
    result, run = results["nodata"], runs["nodata"]
    assert isinstance(result.error, DeterministicTrialError) and "ClientStartError: client actors failed to start" in str(result.error)
    assert (Path(result.path) / "error.txt").read_text().count("Failure #") == 1  # one attempt, no retry
    assert run.info.status == "FAILED" and run.data.tags[S.TAG_ERROR_DETERMINISTIC] == "true"
    assert run.data.tags[S.TAG_ERROR].startswith("ClientStartError: client actors failed to start") and str(tmp_path / "none") in run.data.tags[S.TAG_ERROR]
    # the sweep's console line of it: the reason, the MLflow run and Tune's error.txt (actors.trial_failures)
    from actors.trial_failures import failure_lines

    [line] = failure_lines([result], uri, run.info.experiment_id, parent)
    assert line.startswith("nodata: ClientStartError: client actors failed to start") and "\n" not in line
    assert line.endswith(f" (MLflow run {run.info.run_id}; traceback: {result.path}/error.txt)")
