"""The tracking schema spells the MLflow names runs have always had (renaming one orphans old runs)."""
import pytest

from fedrsu.common import tracking_schema as S


def test_metric_keys():
    assert (S.TRAIN_LOSS, S.train_part("chamfer"), S.SEEN_EPE3D, S.eval_metric(S.UNSEEN, "accr")) == (
        "train/loss", "train/chamfer", "seen/epe3d", "unseen/accr")
    assert S.client_metric("dair_v2x/yizhuang02", "epe3d") == "client/dair_v2x/yizhuang02/epe3d"
    assert (S.pfl_mean("epe3d"), S.pfl_std("accs"), S.pfl_metric("epe3d_improved_ratio")) == (
        "pfl/epe3d_mean", "pfl/accs_std", "pfl/epe3d_improved_ratio")
    assert S.comm_client_bytes("ips300/PC1", "up") == "comm/client/ips300/PC1/bytes_up"
    assert (S.COMM_BYTES_DOWN, S.PARTICIPATION_PARTIAL, S.TIME_SIM_CLOCK_S, S.TIME_STARTUP_S, S.TIME_EVAL_S) == (
        "comm/bytes_down", "participation/partial", "time/sim_clock_s", "time/startup_s", "time/eval_s")
    assert S.FAULT_RESUMED_FROM_ROUND == "fault/resumed_from_round"
    assert dict(S.SUMMARY_TOTALS) == {"comm/bytes_up": "summary/bytes_up", "comm/bytes_down": "summary/bytes_down",
                                      "time/round_s": "summary/train_time_s", "time/eval_s": "summary/eval_time_s"}
    with pytest.raises(ValueError):
        S.eval_metric("client", "epe3d")


def test_client_keys_parse_back():
    cid = "dair_v2x/yizhuang02"
    assert S.parse_client_metric(S.client_metric(cid, "epe3d")) == (cid, "epe3d")
    assert S.parse_client_metric(S.comm_client_bytes(cid, "down")) is None
    assert S.parse_client_metric("client/x") is None and S.parse_client_metric("seen/epe3d") is None
    flat = {S.client_metric(cid, "epe3d"): 0.5, S.client_metric("a", "accs"): 1, S.SEEN_EPE3D: 0.2}
    assert S.client_metrics(flat) == {cid: {"epe3d": 0.5}, "a": {"accs": 1.0}}
    assert S.read_client_table(S.client_table_csv(flat)) == S.client_metrics(flat)


def test_tags_and_artifacts():
    assert (S.TAG_KIND, S.TAG_PARENT_RUN, S.TAG_TRIAL_ID, S.TAG_MODELS, S.TAG_RESUMES) == (
        "fedrsu.kind", "mlflow.parentRunId", "fedrsu.trial_id", "fedrsu.models", "fedrsu.resumes")
    assert S.TRIAL_TAGS == ("algorithm", "backbone", "preset", "participation", "participation_fraction", "M", "V",
                            "seed", "grid", "trial")
    assert (S.participation_tag(1.0), S.participation_tag(0.5)) == ("full", "partial")
    assert S.tag_filter(S.TAG_KIND, S.KIND_SWEEP) == "tags.`fedrsu.kind` = 'sweep'"
    assert S.round_artifact(7) == "rounds/round_0007.json" and S.CONFIG_ARTIFACT == "config.yaml"
    assert (S.CLIENT_TABLE, S.CLIENT_TABLE_JSON) == ("client_metrics.csv", "client_metrics.json")
    assert S.model_artifact(S.GLOBAL_MODEL) == "model/global.npz"
    assert S.model_artifact(S.client_model("ips300/PC1")) == "model/client/ips300/PC1.npz"
    names = [S.GLOBAL_MODEL, S.client_model("a/b")]
    assert S.parse_models_tag(S.models_tag(names)) == names and S.parse_models_tag(None) == []
    assert S.latest_per_step([(1, 5, 2.0), (0, 1, 1.0), (1, 9, 3.0), (1, 2, 9.0)]) == [(0, 1.0), (1, 3.0)]


def test_round_record_metrics_keys():
    from fedrsu.fl.round import RoundRecord

    rec = RoundRecord(round=0, sampled=["a", "b"], arrived=["a"], dropped={"b": "late"}, loss=1.0,
                      loss_parts={"chamfer": 0.7, "smoothness": 0.3}, bytes_down=10, bytes_up=4, client_steps={"a": 2},
                      duration_s=0.1, client_bytes_down={"a": 10}, client_bytes_up={"a": 4},
                      causes={"b": "not trained"})
    assert set(rec.metrics()) == {
        "comm/client/a/bytes_down", "comm/client/a/bytes_up", "train/loss", "train/chamfer", "train/smoothness",
        "participation/sampled", "participation/arrived", "participation/dropped", "participation/partial",
        "participation/failed", "comm/bytes_down", "comm/bytes_up", "time/round_s", "time/sim_round_s", "time/sim_clock_s"}
    assert rec.metrics()["participation/dropped"] == 1 and rec.metrics()["train/chamfer"] == 0.7
    assert rec.metrics()["participation/failed"] == 0  # b was dropped before training: not asked, so not failed
    assert rec.asked == ["a"] and rec.failed == {} and rec.participants() == {"asked": ["a"], "dropped": {"b": "late"},
                                                                             "causes": {"b": "not trained"}}


def test_failure_names_and_tables():
    assert (S.PARTICIPATION_FAILED, S.PARTICIPANTS, S.FAULT_NO_RETRY) == ("participation/failed", "participants", "fault/no_retry")
    assert (S.TAG_ERROR, S.TAG_ERROR_DETERMINISTIC) == ("fedrsu.error", "fedrsu.error_deterministic")
    assert (S.CLIENT_FAILURES_TABLE, S.DROPPED_TABLE) == ("client_failures.csv", "dropped_clients.csv")
    assert (S.CAUSE_ERROR, S.CAUSE_FAULT, S.CAUSE_LATE, S.CAUSE_NOT_TRAINED) == ("error", "fault", "late", "not trained")
    row = {"client": "a/b", "asked": 3, "failed": 2, "late": 0, "failed_rounds": [0, 2], "last_round": 2,
           "last_reason": 'ValueError: bad, "quoted"\nsecond line'}
    text = S.write_table(S.CLIENT_FAILURES_COLUMNS, [row])
    assert text.splitlines()[0] == "client,asked,failed,late,failed_rounds,last_round,last_reason"
    assert S.read_client_failures(text) == {"a/b": {k: v for k, v in row.items() if k != "client"}}
    drops = [{"round": 1, "client": "a/b", "cause": S.CAUSE_FAULT, "reason": "actor died: x"}]
    assert S.read_dropped_table(S.write_table(S.DROPPED_COLUMNS, drops)) == drops


def test_mlflow_names():
    """Tags that mean one thing each, MLflow's own tag names, model names MLflow accepts."""
    assert (S.TAG_PRESET, S.TAG_SCALE_PRESET) == ("preset", "scale_preset")  # trial: model preset; parent: scale preset
    assert S.TAG_PRESET in S.TRIAL_TAGS and S.TAG_SCALE_PRESET not in S.TRIAL_TAGS
    assert (S.TAG_SOURCE_NAME, S.TAG_SOURCE_TYPE) == ("mlflow.source.name", "mlflow.source.type")
    assert (S.TAG_GIT_COMMIT, S.TAG_GIT_BRANCH, S.TAG_GIT_DIRTY) == (
        "mlflow.source.git.commit", "mlflow.source.git.branch", "mlflow.source.git.dirty")
    assert (S.TAG_EXPERIMENT_KIND, S.EXPERIMENT_KIND_TRAINING) == ("mlflow.experimentKind", "custom_model_development")
    assert S.TAG_DATASET_CONTEXT == "mlflow.data.context" and S.dataset_name("dair_v2x/yizhuang02", "train") == "dair_v2x/yizhuang02/train"
    from mlflow.utils import mlflow_tags
    from mlflow.utils.validation import _validate_logged_model_name

    assert (mlflow_tags.MLFLOW_SOURCE_NAME, mlflow_tags.MLFLOW_GIT_COMMIT, mlflow_tags.MLFLOW_DATASET_CONTEXT) == (
        S.TAG_SOURCE_NAME, S.TAG_GIT_COMMIT, S.TAG_DATASET_CONTEXT)
    assert S.mlflow_model_name(S.GLOBAL_MODEL) == "model" and S.model_uri("abc") == "runs:/abc/model"
    trial = {S.TAG_GRID: "paper_gfl", S.TAG_ALGORITHM: "fedavg", S.TAG_BACKBONE: "flowstep3d", S.TAG_SEED: "0"}
    assert S.mlflow_model_name(S.GLOBAL_MODEL, trial) == "paper_gfl-fedavg-flowstep3d"
    assert S.model_uri("abc", S.GLOBAL_MODEL, trial) == "runs:/abc/paper_gfl-fedavg-flowstep3d"
    assert S.mlflow_model_name(S.GLOBAL_MODEL, {**trial, S.TAG_GRID: "my grid.v2"}) == "my-grid-v2-fedavg-flowstep3d"
    assert S.mlflow_model_name(S.client_model("a/b"), trial) == "client-a-b"  # a client's model: its id alone
    assert S.registered_model_name_error("fedrsu-smoke") is None
    assert "cannot name" in S.registered_model_name_error("a/b") and "non-empty" in S.registered_model_name_error(" ")
    assert S.mlflow_model_name(S.client_model("dair_v2x/yizhuang02")) == "client-dair_v2x-yizhuang02"
    assert S.model_uri("abc", S.client_model("ips300/PC1")) == "runs:/abc/client-ips300-PC1"
    for name in (S.GLOBAL_MODEL, S.client_model("a/b.c:d%e'f\"g")):
        _validate_logged_model_name(S.mlflow_model_name(name))  # raises on a name MLflow refuses
        _validate_logged_model_name(S.mlflow_model_name(name, {**trial, S.TAG_GRID: "g/r:i.d%'\""}))
    with pytest.raises(ValueError):
        S.mlflow_model_name("client/")
    assert (S.SWEEP_TRIALS, S.SWEEP_FINISHED, S.SWEEP_FAILED, S.SWEEP_WALL_S, S.SWEEP_BEST_SEEN_EPE3D) == (
        "sweep/trials", "sweep/finished", "sweep/failed", "sweep/wall_s", "sweep/best_seen_epe3d")
    assert (S.COMPARISON_TABLE, S.SWEEP_SUMMARY, S.REPORT_DIR) == ("comparison_table.txt", "sweep_summary.json", "report")


def test_mlflow_names_put_the_runs_workings_after_the_results():
    """In MLflow (only) the per-client, communication, participation, time, checkpoint, fault, async and privacy
    metrics carry the ``zz/`` prefix, so that MLflow's name-sorted chart sections open on the results; reading back
    gives the fedrsu key, for runs written before the prefix too."""
    cid = "dair_v2x/yizhuang02"
    workings = [S.client_metric(cid, "epe3d"), S.comm_client_bytes(cid, "up"), S.COMM_BYTES_UP, S.metric(S.COMM, "new"),
                S.PARTICIPATION_SAMPLED, S.TIME_ROUND_S, S.CHECKPOINT_WEIGHTS_SUM, S.FAULT_RESUMED_FROM_ROUND,
                S.ASYNC_STALENESS_MEAN, S.PRIVACY_EPSILON, S.COMM_PRIVACY_BYTES_UP]
    results = [S.SEEN_EPE3D, S.UNSEEN_EPE3D, S.pfl_mean("epe3d"), S.zero_flow_metric(S.SEEN, "epe3d"), S.VAL_EPE3D,
               S.TRAIN_LOSS, S.SUMMARY_BYTES_UP, S.SWEEP_TRIALS, S.ROUND]
    for key in workings:
        name = S.mlflow_metric_name(key)
        assert name == f"zz/{key}" and S.metric_key(name) == key and S.mlflow_metric_names(key) == (name, key)
    for key in results:
        assert S.mlflow_metric_name(key) == key == S.metric_key(key) and S.mlflow_metric_names(key) == (key,)
    sections = sorted({n.rsplit("/", 1)[0] for n in map(S.mlflow_metric_name, workings + results) if "/" in n})
    first_working = min(i for i, s in enumerate(sections) if s.startswith("zz/"))
    assert all(not s.startswith("zz/") for s in sections[:first_working]) and sections[first_working - 1] == "zero_flow/seen"
    assert S.metric_keys({"zz/comm/bytes_up": 1.0, "comm/bytes_down": 2.0, "seen/epe3d": 3.0}) == {
        "comm/bytes_up": 1.0, "comm/bytes_down": 2.0, "seen/epe3d": 3.0}  # an older run's names read as they are
    assert S.client_metrics(S.metric_keys({f"zz/client/{cid}/epe3d": 0.5})) == {cid: {"epe3d": 0.5}}
