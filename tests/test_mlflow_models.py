"""What MLflow itself understands of a run, on real parts: a real SQLite store, real FL runs logged as a
trial logs them (``TrialRun``), and a real Ray Tune sweep through ``python -m fedrsu.sweep``.

- the final model(s) are MLflow models named ``<grid>-<algorithm>-<backbone>`` (global) and ``client-<id>``:
  ``mlflow.pytorch.load_model(uri)`` returns the backbone, which predicts the flow of a sampled synthetic pair
  exactly as the logged npz weights do; with a signature and an input example; Local and personalised runs log
  each client's model: Ditto's personal model, and the model FedPer (own head on the global body) and FedAvg+FT
  (fine-tuned) score a client with, which reproduces that client's logged personalised metrics;
- they serve: ``mlflow.pyfunc.load_model(uri).predict`` on the logged input example and on a plain ``{pc1, pc2}``
  dict of (N, 3) arrays returns the (N, 3) flow, and so does ``mlflow models predict`` (a real subprocess) on the
  JSON of a real shard pair; a global model registered under a name loads as ``models:/NAME/1``, and the sweep's
  ``--register-model`` registers each trial's global model with its algorithm, seed and run id (the session's one
  CLI sweep, ``cli_sweep`` in conftest.py);
- runs carry their source (``mlflow.source.name``, the git commit of this checkout);
- the client shards are dataset inputs with a digest of the shard file;
- the parent run's scale preset is ``scale_preset`` (``preset`` is the trial's model preset);
- after a sweep the parent run holds the comparison table, summary metrics and the report;
- the experiment is a model-training experiment, so ``mlflow ui`` opens on its runs (headless Chromium).
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import yaml
from mlflow.tracking import MlflowClient

from conftest import CLI_SWEEP_GROUP, tiny_config, write_grid
from fedrsu.common import tracking_schema as S

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
PERSONALISED = ("ditto", "fedper", "fedavg_ft")  # the global model and each client's own
ALGORITHMS = ("fedavg", "local", *PERSONALISED)
REGISTERED = "mm-registered"  # the store's FedAvg and Ditto runs register their global models under it, in order


def run_name(alg: str) -> str:
    return f"mm-{alg}-trial"


def git_head() -> str | None:
    out = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True)
    return out.stdout.strip() if out.returncode == 0 else None


def final_models(exp) -> dict:
    """What the trial logs: the server actor's ``final_models``."""
    from actors.server_actor import final_models as server_final_models

    return server_final_models(exp)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """In-process runs (FedAvg, Local and the personalised ones) logged through ``TrialRun`` into a fresh SQLite store."""
    from actors.tracking import TrialRun, prepare_experiment, shard_example, start_parent_run
    from actors.trial import log_shard_inputs, trial_tags
    from fedrsu.runs.in_process import in_process_experiment

    root = tmp_path_factory.mktemp("mlflow_models")
    uri = S.default_tracking_uri(root)
    exp_id = prepare_experiment(uri, "mm-test", root / "mlartifacts")
    parent = start_parent_run(uri, exp_id, "sweep-mm", {S.TAG_GRID: "mm", S.TAG_PRESET: "smoke"}, {})
    runs = {}
    for alg in ALGORITHMS:
        cfg = tiny_config(fl={"algorithm": alg, "rounds": 1}, data={"num_points": 128})
        run = TrialRun(uri, exp_id, parent, run_name(alg), tags=trial_tags(cfg, "mm", run_name(alg)), params=cfg.to_dict())
        exp = in_process_experiment(cfg)
        metrics = None
        for metrics in exp.rounds():
            run.log_metrics(metrics, step=metrics[S.ROUND])
        log_shard_inputs(run, cfg)
        models = final_models(exp)
        register = REGISTERED if alg in ("fedavg", "ditto") else None
        run.log_final(metrics, models, model_config=cfg.model, input_example=shard_example(cfg.data), register_as=register)
        run.finish()
        exp.close()
        runs[alg] = (run.run_id, cfg, models)
    MlflowClient(uri).set_terminated(parent)
    return SimpleNamespace(uri=uri, exp_id=exp_id, parent=parent, runs=runs, root=root)


def synthetic_batch(cfg, n_points: int = 128):
    """A real synthetic test pair of the first seen client, sampled and collated as the clients do."""
    from fedrsu.data.training.batching import collate, sample_pair
    from fedrsu.data.training.sources import load_client_data

    data = load_client_data(cfg.data, cfg.data.clients[0])
    return collate([sample_pair(data.test[0], n_points, np.random.default_rng(1))])


def run_model_uri(uri: str, run_id: str, name: str = S.GLOBAL_MODEL) -> str:
    """``runs:/<id>/<MLflow model name>`` of a logged model (the run's tags name its global one)."""
    return S.model_uri(run_id, name, MlflowClient(uri).get_run(run_id).data.tags)


def check_model(uri: str, run_id: str, name: str, cfg, weights) -> None:
    """``runs:/<id>/<name>`` loads as the trial's backbone and predicts as the logged weights do."""
    import mlflow
    import mlflow.pytorch
    from mlflow.models import Model

    from actors.tracking import build_module
    from dashboards.store import load_pytorch_model
    from fedrsu.sceneflow.backbones import build_backbone

    mlflow.set_tracking_uri(uri)
    model_uri = run_model_uri(uri, run_id, name)
    module = mlflow.pytorch.load_model(model_uri)
    assert type(module) is type(build_backbone(cfg.model.backbone, cfg.model.preset))
    assert type(module).__module__.startswith("fedrsu.sceneflow.backbones.")
    batch = synthetic_batch(cfg)
    with torch.no_grad():
        flow = module(batch.pc1, batch.pc2)[-1]
        want = build_module(cfg.model, weights)(batch.pc1, batch.pc2)[-1]
    assert flow.shape == batch.pc1.shape and torch.isfinite(flow).all()
    torch.testing.assert_close(flow, want)
    assert np.abs(flow.numpy()).max() > 0  # a prediction, not zeros
    again = load_pytorch_model(uri, run_id, name)  # the dashboards' reader, from any fluent tracking URI
    with torch.no_grad():
        torch.testing.assert_close(again(batch.pc1, batch.pc2)[-1], flow)
    info = mlflow.models.get_model_info(model_uri)
    assert info.flavors.keys() >= {"pytorch", "python_function"} and info.model_id
    assert info.flavors["python_function"]["loader_module"] == "actors.flow_model"
    assert [i.name for i in info.signature.inputs.inputs] == ["pc1", "pc2"]
    assert [o.name for o in info.signature.outputs.inputs] == ["flow"]
    assert info.metadata["backbone"] == cfg.model.backbone and info.metadata["preset"] == cfg.model.preset
    local = mlflow.artifacts.download_artifacts(model_uri)
    example = Model.load(local).load_input_example(local)
    assert set(example) == {"pc1", "pc2"} and example["pc1"].shape == (cfg.data.num_points, 3)
    with torch.no_grad():
        out = module(*(torch.from_numpy(np.asarray(example[k], np.float32))[None] for k in ("pc1", "pc2")))[-1]
    assert out.shape == (1, cfg.data.num_points, 3)


def test_final_models_load_back_as_working_backbones(store):
    client = MlflowClient(store.uri)
    for alg, (run_id, cfg, models) in store.runs.items():
        logged = client.search_logged_models(experiment_ids=[store.exp_id], filter_string=f"source_run_id = '{run_id}'")
        names = sorted(m.name for m in logged)
        global_name = f"mm-{alg}-{cfg.model.backbone}"  # <grid>-<algorithm>-<backbone>
        assert names == sorted(S.mlflow_model_name(n, client.get_run(run_id).data.tags) for n in models), alg
        if alg == "fedavg":
            assert names == [global_name]
        elif alg in PERSONALISED:  # the global model and each client's personal model
            assert global_name in names and len(names) == 1 + len(cfg.data.clients)
        else:  # Local: each client's own model, no global one
            assert all(n.startswith("client-") for n in names) and len(names) == len(cfg.data.clients)
        for m in logged:
            assert m.tags[S.TAG_MODEL] in models and m.tags[S.TAG_SOURCE_NAME] == S.SOURCE_NAME  # not default_worker.py
            if m.name != global_name:
                assert S.client_model(m.tags[S.TAG_MODEL_CLIENT]) == m.tags[S.TAG_MODEL]
        for name in sorted(models)[:2]:
            check_model(store.uri, run_id, name, cfg, models[name])
        # the raw weights stay next to them
        assert S.parse_models_tag(client.get_run(run_id).data.tags[S.TAG_MODELS]) == list(models)
        npz = {a.path for a in client.list_artifacts(run_id, S.MODEL_DIR)}
        assert (S.model_artifact(S.GLOBAL_MODEL) in npz) == (S.GLOBAL_MODEL in models)
        assert (f"{S.MODEL_DIR}/{S.CLIENT}" in npz) == any(n != S.GLOBAL_MODEL for n in models)


def real_pair(cfg, n_points: int) -> dict[str, np.ndarray]:
    """The first ``n_points`` of both clouds of the first pair of the run's first test shard, as stored (not centred)."""
    from fedrsu.data.shards import read_shard
    from fedrsu.data.training.manifest import shard_manifest

    entry = next(e for e in shard_manifest(cfg.data).entries if e.split == "test" and e.present)
    pair = read_shard(entry.path).pairs[0]
    return {k: np.ascontiguousarray(getattr(pair, k)[:n_points], np.float32) for k in ("pc1", "pc2")}


def backbone_flow(model_uri: str, pair: dict[str, np.ndarray]) -> np.ndarray:
    """The logged backbone module's final flow for ``pair`` centred on pc1's centroid (as the pyfunc flavour centres)."""
    import mlflow.pytorch

    from actors.flow_model import centred

    module = mlflow.pytorch.load_model(model_uri)
    pc1, pc2 = (torch.from_numpy(c)[None] for c in centred(pair["pc1"], pair["pc2"]))
    with torch.no_grad():
        return module(pc1, pc2)[-1][0].numpy()


def test_logged_models_serve_through_pyfunc(store):
    """``mlflow.pyfunc.load_model(uri).predict``, on the logged input example and on a plain ``{pc1, pc2}`` dict of
    (N, 3) arrays of a real shard pair (clouds of different sizes), returns the final (N, 3) flow the backbone
    predicts (not a list); raw and centred clouds give the same flow; an input off the signature is refused."""
    import mlflow
    import mlflow.pyfunc
    from mlflow.exceptions import MlflowException

    from actors.flow_model import centred

    mlflow.set_tracking_uri(store.uri)
    ditto_id, _, ditto_models = store.runs["ditto"]
    cases = [("fedavg", S.GLOBAL_MODEL), ("ditto", next(n for n in sorted(ditto_models) if n != S.GLOBAL_MODEL))]
    for alg, name in cases:
        run_id, cfg, _ = store.runs[alg]
        model_uri = run_model_uri(store.uri, run_id, name)
        model = mlflow.pyfunc.load_model(model_uri)
        example = model.input_example
        assert set(example) == {"pc1", "pc2"} and example["pc1"].shape == (cfg.data.num_points, 3)
        assert [i.name for i in model.metadata.get_input_schema().inputs] == ["pc1", "pc2"]
        flow = model.predict(example)
        assert isinstance(flow, np.ndarray) and flow.shape == (cfg.data.num_points, 3) and flow.dtype == np.float32
        np.testing.assert_allclose(flow, backbone_flow(model_uri, example), rtol=1e-5, atol=1e-6)
        assert np.isfinite(flow).all() and np.abs(flow).max() > 0, (alg, name)
        pair = real_pair(cfg, 48)
        pair["pc2"] = pair["pc2"][:40]
        out = model.predict(pair)
        assert out.shape == (48, 3) and out.dtype == np.float32
        np.testing.assert_allclose(out, backbone_flow(model_uri, pair), rtol=1e-5, atol=1e-6)
        shifted = dict(zip(("pc1", "pc2"), centred(pair["pc1"], pair["pc2"])))
        np.testing.assert_allclose(model.predict(shifted), out, rtol=1e-4, atol=1e-5)
        import pandas as pd  # the UI's usage snippet: predict(pd.DataFrame(data)), one (x, y, z) row per point

        same_size = {k: v[:40] for k, v in pair.items()}
        np.testing.assert_allclose(model.predict(pd.DataFrame({k: list(v) for k, v in same_size.items()})),
                                   model.predict(same_size), rtol=1e-6, atol=1e-7)
        with pytest.raises(MlflowException, match="Shape of input"):  # a batch (B, N, 3) is not the signature's (N, 3)
            model.predict({k: v[None] for k, v in pair.items()})
    assert not np.allclose(mlflow.pyfunc.load_model(run_model_uri(store.uri, ditto_id)).predict(pair), out)


def test_registered_global_models_load_by_name(store):
    """The FedAvg and Ditto runs registered their global models under one name: versions 1 and 2, tagged with the
    trial's algorithm, seed and run id; ``models:/NAME/1`` loads through pyfunc (and as the backbone through the
    PyTorch flavour) and predicts as the run's own model; registering the same logged model again adds no version."""
    import mlflow
    import mlflow.pyfunc
    import mlflow.pytorch

    from actors.tracking import register_model

    client = MlflowClient(store.uri)
    versions = sorted(client.search_model_versions(f"name = '{REGISTERED}'"), key=lambda v: int(v.version))
    assert [int(v.version) for v in versions] == [1, 2]
    for version, alg in zip(versions, ("fedavg", "ditto")):
        run_id, cfg, _ = store.runs[alg]
        assert version.tags == {"algorithm": alg, "seed": str(cfg.seed), "run_id": run_id} and version.run_id == run_id
    mlflow.set_tracking_uri(store.uri)
    fedavg_id, cfg, _ = store.runs["fedavg"]
    model = mlflow.pyfunc.load_model(f"models:/{REGISTERED}/1")
    pair = real_pair(cfg, 32)
    np.testing.assert_allclose(model.predict(pair), mlflow.pyfunc.load_model(run_model_uri(store.uri, fedavg_id)).predict(pair),
                               rtol=1e-6, atol=1e-7)
    assert type(mlflow.pytorch.load_model(f"models:/{REGISTERED}/2")).__module__.startswith("fedrsu.sceneflow.backbones.")
    model_id = versions[0].source.removeprefix("models:/")
    assert register_model(store.uri, REGISTERED, model_id, fedavg_id, client.get_run(fedavg_id).data.tags) == 1
    assert len(client.search_model_versions(f"name = '{REGISTERED}'")) == 2


def test_a_failed_registration_leaves_the_trained_run_standing(store):
    """A registry that refuses the version (here: a name with '/') does not fail the trial's finish: its models are
    logged and the run says why it has no registered version (``fedrsu.register_error``)."""
    from actors.tracking import TrialRun, prepare_experiment
    from actors.trial import trial_tags

    _, cfg, models = store.runs["fedavg"]
    exp_id = prepare_experiment(store.uri, "mm-register-error", store.root / "mlartifacts")  # its own experiment: the
    # store's run count stays
    run = TrialRun(store.uri, exp_id, store.parent, "mm-refused", tags=trial_tags(cfg, "mm", "mm-refused"), params={})
    ids = run.log_final({S.ROUND: 0}, {S.GLOBAL_MODEL: models[S.GLOBAL_MODEL]}, model_config=cfg.model,
                        register_as="team/flow")
    run.finish()
    assert list(ids) == [S.GLOBAL_MODEL]
    tags = MlflowClient(store.uri).get_run(run.run_id).data.tags
    assert tags[S.TAG_REGISTER_ERROR].startswith("team/flow: MlflowException") and "team/flow" in tags[S.TAG_REGISTER_ERROR]


def test_mlflow_models_predict_cli_on_a_shard_pair(store, tmp_path):
    """``mlflow models predict -m runs:/<id>/<name> -i <json> -t json --env-manager local`` in a real subprocess, the JSON
    built from an .npz of a real shard pair: the predictions are the pyfunc model's flow."""
    import mlflow
    import mlflow.pyfunc

    run_id, cfg, _ = store.runs["fedavg"]
    npz = tmp_path / "pair.npz"
    np.savez(npz, **real_pair(cfg, 32))
    with np.load(npz) as z:
        pair = {k: z[k] for k in ("pc1", "pc2")}
    request, answer = tmp_path / "in.json", tmp_path / "out.json"
    request.write_text(json.dumps({"inputs": {k: v.tolist() for k, v in pair.items()}}))
    model_uri = run_model_uri(store.uri, run_id)
    proc = subprocess.run([str(Path(sys.executable).with_name("mlflow")), "models", "predict", "-m", model_uri,
                           "-i", str(request), "-t", "json", "--env-manager", "local", "-o", str(answer)],
                          env={**os.environ, "MLFLOW_TRACKING_URI": store.uri}, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = np.asarray(json.loads(answer.read_text())["predictions"], np.float32)
    mlflow.set_tracking_uri(store.uri)
    want = mlflow.pyfunc.load_model(model_uri).predict(pair)
    assert got.shape == (32, 3)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_personalised_client_models_score_as_the_clients_did(store):
    """FedPer keeps no full personal model (its head on the global body) and FedAvg+FT fine-tunes at evaluation:
    each client's logged ``client-<id>`` model loads with ``mlflow.pytorch.load_model`` and, scored on that
    client's test split, gives exactly the personalised metrics the run logged for the client; the global model
    does not. FedPer's client model is the global body with the client's own head."""
    import mlflow
    import mlflow.pytorch

    from fedrsu.common import params as P
    from fedrsu.fl.algorithm import head_keys
    from fedrsu.fl.algorithms import build_algorithm
    from fedrsu.fl.plan import plan_clients
    from fedrsu.rsu.client import RSUClient

    mlflow.set_tracking_uri(store.uri)
    for alg in ("fedper", "fedavg_ft"):
        run_id, cfg, models = store.runs[alg]
        plan = plan_clients(cfg, build_algorithm(cfg.fl.algorithm, cfg.fl.hparams))
        assert sorted(models) == sorted([S.GLOBAL_MODEL, *(S.client_model(c) for c in plan.population)]), alg
        logged = S.metric_keys(MlflowClient(store.uri).get_run(run_id).data.metrics)  # the last round's values
        global_weights = models[S.GLOBAL_MODEL]
        for cid in plan.population:
            module = mlflow.pytorch.load_model(run_model_uri(store.uri, run_id, S.client_model(cid)), map_location="cpu")
            weights = P.get_params(module)
            scorer = RSUClient(plan.spec(cid), cfg)  # scores the weights it is given (personal=False)
            mine = scorer.evaluate(weights, personal=False).sums.means()
            want = logged[S.client_metric(cid, "epe3d")]
            assert mine["epe3d"] == pytest.approx(want, rel=1e-5, abs=1e-7), (alg, cid)
            assert scorer.evaluate(global_weights, personal=False).sums.means()["epe3d"] != pytest.approx(want, rel=1e-5)
            if alg == "fedper":
                head = set(head_keys(module))
                assert head and all(np.array_equal(weights[k], global_weights[k]) for k in weights if k not in head)
                assert not all(np.array_equal(weights[k], global_weights[k]) for k in head), cid


def test_client_actors_build_the_personalised_models_the_in_process_run_logged(store, ray_local):
    """The same FedPer run with its clients as Ray actors (the server actor's path): each client actor builds its
    evaluated model through the executor's ``client_call``, with the weights the in-process run logged."""
    from actors.launch import local_server
    from fedrsu.runs.in_process import in_process_experiment

    run_id, cfg, logged = store.runs["fedper"]
    with local_server(cfg) as exp:
        exp.run()
        got = final_models(exp)
    assert sorted(got) == sorted(logged)
    for name, weights in logged.items():
        for k, v in weights.items():
            np.testing.assert_allclose(got[name][k], v, rtol=1e-5, atol=1e-6, err_msg=f"{name} {k}")
    plain = in_process_experiment(tiny_config(fl={"algorithm": "fedavg", "rounds": 1}, data={"num_points": 128}))
    try:  # an algorithm that does not personalise keeps the global model only (no client is asked)
        plain.run()
        assert list(final_models(plain)) == [S.GLOBAL_MODEL]
    finally:
        plain.close()


def test_source_tags_datasets_and_tag_names(store):
    from fedrsu.data.digests import shard_fingerprint
    from fedrsu.data.training.manifest import shard_manifest

    client = MlflowClient(store.uri)
    exp = client.get_experiment(store.exp_id)
    assert exp.tags[S.TAG_EXPERIMENT_KIND] == S.EXPERIMENT_KIND_TRAINING
    parent = client.get_run(store.parent)
    assert parent.data.tags[S.TAG_SCALE_PRESET] == "smoke" and S.TAG_PRESET not in parent.data.tags
    head = git_head()
    for run in [parent, *(client.get_run(r) for r, _, _ in store.runs.values())]:
        tags = run.data.tags
        assert tags[S.TAG_SOURCE_NAME] == S.SOURCE_NAME and tags[S.TAG_SOURCE_TYPE] == S.SOURCE_TYPE
        if head is not None:
            assert tags[S.TAG_GIT_COMMIT] == head and tags[S.TAG_GIT_DIRTY] in ("true", "false")
    for alg, (run_id, cfg, _) in store.runs.items():
        run = client.get_run(run_id)
        assert run.data.tags[S.TAG_PRESET] == cfg.model.preset  # on a trial run: the model preset
        inputs = run.inputs.dataset_inputs
        expected = {S.dataset_name(e.client, e.split): (e.path, e.split) for e in shard_manifest(cfg.data).entries}
        assert {i.dataset.name for i in inputs} == set(expected) and len(inputs) == len(expected)
        assert {n.rsplit("/", 1)[0] for n in expected if n.endswith("/train")} == set(cfg.data.clients)
        assert {n.rsplit("/", 1)[0] for n in expected if n.endswith("/test")} >= set(cfg.data.unseen_clients)
        for i in inputs:
            path, split = expected[i.dataset.name]
            assert path.exists() and i.dataset.digest == shard_fingerprint(path)
            assert json.loads(i.dataset.source) == {"uri": path.as_uri()} and i.dataset.source_type == "local"
            assert {t.key: t.value for t in i.tags} == {S.TAG_DATASET_CONTEXT: split}
            assert json.loads(i.dataset.profile)["bytes"] == path.stat().st_size
    # a resumed parent run of an older fedrsu gets its scale preset under its own name
    from actors.tracking import reopen_parent_run

    old = client.create_run(store.exp_id, tags={S.TAG_KIND: S.KIND_SWEEP, S.TAG_PRESET: "laptop"}).info.run_id
    assert reopen_parent_run(store.uri, old) == 1
    tags = client.get_run(old).data.tags
    assert tags[S.TAG_SCALE_PRESET] == "laptop" and S.TAG_PRESET not in tags
    client.delete_run(old)


def test_readers_take_the_scale_preset_from_its_own_tag(store):
    from dashboards.runs import Sweep, load_sweeps

    (sweep,) = load_sweeps(store.uri, ["mm-test"], sweep=store.parent, include_unfinished=True)
    assert sweep.scale_preset == "smoke"
    assert {r.preset for r in sweep.runs} == {"tiny"}  # the trials' model preset
    assert Sweep("e", "t", [], tags={S.TAG_PRESET: "paper"}).scale_preset == "paper"  # a parent of an older fedrsu


@pytest.mark.xdist_group(CLI_SWEEP_GROUP)
def test_sweep_cli_logs_models_inputs_and_parent_results(cli_sweep):
    """A real two-trial Tune sweep through the CLI (``--register-model mm-sweep``; the session's one, ``cli_sweep`` in
    conftest.py, which tests/test_sweep.py reads too): models, inputs and the parent run's record."""
    out = cli_sweep.out
    uri = S.default_tracking_uri(cli_sweep.project)
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("fedrsu-mm")
    assert exp.tags[S.TAG_EXPERIMENT_KIND] == S.EXPERIMENT_KIND_TRAINING
    (parent,) = client.search_runs([exp.experiment_id], S.tag_filter(S.TAG_KIND, S.KIND_SWEEP))
    pid = parent.info.run_id
    assert parent.data.tags[S.TAG_SCALE_PRESET] == S.NO_PRESET and S.TAG_PRESET not in parent.data.tags
    if git_head():
        assert parent.data.tags[S.TAG_GIT_COMMIT] == git_head()
    m = parent.data.metrics
    assert (m[S.SWEEP_TRIALS], m[S.SWEEP_FINISHED], m[S.SWEEP_FAILED]) == (2.0, 2.0, 0.0) and m[S.SWEEP_WALL_S] > 0
    top = {a.path for a in client.list_artifacts(pid)}
    assert {S.COMPARISON_TABLE, S.SWEEP_SUMMARY, S.REPORT_DIR} <= top
    from dashboards.store import read_text_artifact

    table = read_text_artifact(client, pid, S.COMPARISON_TABLE)
    assert table.strip() and table.strip() in out and table.count("FINISHED") == 2
    summary = json.loads(read_text_artifact(client, pid, S.SWEEP_SUMMARY))
    assert summary["num_trials"] == 2 and summary["finished"] == 2 and summary["errors"] == []
    report = {a.path for a in client.list_artifacts(pid, S.REPORT_DIR)}
    assert {f"{S.REPORT_DIR}/report.html", f"{S.REPORT_DIR}/report.md", f"{S.REPORT_DIR}/runs.csv"} <= report
    children = client.search_runs([exp.experiment_id], S.tag_filter(S.TAG_PARENT_RUN, pid))
    assert len(children) == 2
    best = min(c.data.metrics[S.SEEN_EPE3D] for c in children)
    assert m[S.SWEEP_BEST_SEEN_EPE3D] == pytest.approx(best)
    from fedrsu.config import config_from_dict

    for child in children:
        tags = child.data.tags
        cfg = config_from_dict(yaml.safe_load(read_text_artifact(client, child.info.run_id, S.CONFIG_ARTIFACT)))
        assert tags[S.TAG_SOURCE_NAME] == S.SOURCE_NAME and tags[S.TAG_PRESET] == "tiny"
        if git_head():
            assert tags[S.TAG_GIT_COMMIT] == git_head()
        inputs = child.inputs.dataset_inputs
        assert len(inputs) >= len(cfg.data.clients) and all(len(i.dataset.digest) == 16 for i in inputs)
        names = S.parse_models_tag(tags[S.TAG_MODELS])
        from dashboards.store import load_model

        first = names[0]
        assert (first == S.GLOBAL_MODEL) == (tags[S.TAG_ALGORITHM] == "fedavg")
        check_model(uri, child.info.run_id, first, cfg, load_model(client, child.info.run_id, first))
        logged = client.search_logged_models(experiment_ids=[exp.experiment_id],
                                             filter_string=f"source_run_id = '{child.info.run_id}'")
        assert sorted(m.name for m in logged) == sorted(S.mlflow_model_name(n, tags) for n in names)
        if tags[S.TAG_ALGORITHM] == "fedavg":
            assert [m.name for m in logged] == [f"mm-fedavg-{cfg.model.backbone}"]
            fedavg_run, fedavg_seed = child.info.run_id, tags[S.TAG_SEED]
        if tags[S.TAG_ALGORITHM] == "local":  # each client that trained (participation 0.67: not every one)
            assert names and all(n.startswith(f"{S.CLIENT}/") and n.split("/", 1)[1] in cfg.data.clients for n in names)
    # --register-model: the one trial with a global model (FedAvg; Local has none) is version 1
    import mlflow
    import mlflow.pyfunc

    (version,) = client.search_model_versions("name = 'mm-sweep'")
    assert int(version.version) == 1 and version.tags == {"algorithm": "fedavg", "seed": fedavg_seed, "run_id": fedavg_run}
    mlflow.set_tracking_uri(uri)
    model = mlflow.pyfunc.load_model("models:/mm-sweep/1")
    assert model.predict(model.input_example).shape == (128, 3)
    assert "models:/mm-sweep/<version>" in out


def test_sweep_refuses_a_registered_model_name_mlflow_refuses(tmp_path, capsys):
    """``--register-model`` with a '/' is bad input: exit 2 and one error line naming the option, before Ray starts."""
    from fedrsu.sweep import main

    grid = write_grid(tmp_path / "g.yaml", {"fl.algorithm": ["fedavg"]}, name="mm-bad", experiment="fedrsu-mm-bad")
    assert main(["--grid", str(grid), "--project-dir", str(tmp_path), "--register-model", "team/flow"]) == 2
    err = capsys.readouterr().err
    assert "error: option '--register-model': 'team/flow' cannot name a registered model" in err
    assert not (tmp_path / "mlflow.db").exists()


# --------------------------------------------------------------------------- mlflow ui in a real browser
def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"]


@pytest.fixture(scope="module")
def mlflow_ui(store):
    from dashboards.screenshots import mlflow_ui as running_mlflow_ui

    with running_mlflow_ui(store.uri) as base:  # the same real `mlflow ui` the screenshots script starts
        yield base


def _page_text(browser: str, url: str, tmp_path: Path, window: str = "3000,1400") -> str:
    """The text headless Chromium renders at ``url`` (a wide window: the runs table draws only visible columns)."""
    out = subprocess.run([browser, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=30000",
                          f"--window-size={window}", "--dump-dom", url], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-2000:]
    return re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", re.sub(r"<(script|style).*?</\1>", "", out.stdout, flags=re.S)))


def test_mlflow_ui_opens_the_experiment_on_its_runs(store, mlflow_ui, tmp_path):
    """``mlflow ui`` in headless Chromium: the experiment's runs table with the trial runs (not the GenAI page
    "Send your first trace"). MLflow 3.18 picks the page from its workflow switch, not from the experiment tag
    (which is set, for the MLflow versions and hosts that read it): the link is :func:`ui_runs_path`."""
    browser = _chromium()
    if browser is None:
        pytest.skip("chromium is not installed (Debian: apt-get install -y chromium; .ci/run installs it)")
    assert MlflowClient(store.uri).get_experiment(store.exp_id).tags[S.TAG_EXPERIMENT_KIND] == S.EXPERIMENT_KIND_TRAINING
    page = _page_text(browser, f"{mlflow_ui}/{S.ui_runs_path(store.exp_id)}", tmp_path)
    assert "mm-test" in page and "Send your first trace" not in page
    # the runs table: the sweep's parent run, its trial runs nested under it (collapsed: "Expand rows")
    assert "sweep-mm" in page and f"{1 + len(ALGORITHMS)} matching runs" in page and "Expand rows" in page


def test_the_sweeps_link_opens_its_trials_with_the_compared_columns(store, mlflow_ui, tmp_path):
    """The view a sweep saves (``actors.runs_view``, MLflow's shared-view tag) and the link it prints: the grid's
    trial runs, not the collapsed parent, best ``seen/epe3d`` first, with the setting and headline columns."""
    from actors.runs_view import save_runs_view

    browser = _chromium()
    if browser is None:
        pytest.skip("chromium is not installed (Debian: apt-get install -y chromium; .ci/run installs it)")
    key = save_runs_view(store.uri, store.exp_id, "mm", ["fl.algorithm"])
    page = _page_text(browser, f"{mlflow_ui}/{S.ui_runs_path(store.exp_id, key)}", tmp_path)
    assert "Error loading shared view state" not in page and "Sort: seen/epe3d" in page
    assert f"{len(ALGORITHMS)} matching runs" in page and "sweep-mm" not in page  # the trials, every one of them
    for column in ("algorithm", "participation", "backbone", "seed", "seen/epe3d", "unseen/epe3d", "seen/accs",
                   "seen/epe3d_dyn", "zero_flow/seen/epe3d"):
        assert f" {column} " in page, column
    client = MlflowClient(store.uri)
    epe = {a: client.get_run(store.runs[a][0]).data.metrics["seen/epe3d"] for a in ALGORITHMS}
    shown = [epe[a] for a in sorted(ALGORITHMS, key=lambda a: page.index(run_name(a) + " "))]
    assert shown == sorted(shown) and len(set(shown)) > 1  # rows in the order of the metric (ties in any order)


def test_resume_keeps_the_registered_model_of_the_sweep(tmp_path, capsys):
    """A resumed sweep registers where it first did: another ``--register-model`` is bad input (exit 2), before Ray."""
    from actors.sweep_driver import SweepState, sweep_fingerprint
    from fedrsu.runs.grid import load_grid
    from fedrsu.sweep import main

    grid_file = write_grid(tmp_path / "g.yaml", {"fl.algorithm": ["fedavg"]}, name="mm-resume", experiment="fedrsu-mm-resume")
    grid = load_grid(grid_file)
    exp_dir = tmp_path / "ray_results" / "mm-resume-1"
    exp_dir.mkdir(parents=True)
    SweepState(str(grid_file), grid.name, None, [], sweep_fingerprint(grid), [t.name for t in grid.trials()],
               S.default_tracking_uri(tmp_path), "1", "run", [2.0], register_model="mm-first").save(exp_dir)
    assert main(["--grid", str(grid_file), "--project-dir", str(tmp_path), "--resume", str(exp_dir),
                 "--register-model", "mm-other"]) == 2
    err = capsys.readouterr().err
    assert "error: option '--register-model': the sweep in" in err and "registers its models as 'mm-first'" in err


def _chart_sections(page: str) -> list[str]:
    """The chart sections a rendered chart view shows, in order (each heading reads ``<name> (<charts>) Add chart``)."""
    return re.findall(r" (\S+|Model metrics) \(\d+\) Add chart", page)


RESULT_SECTIONS = {S.SEEN, S.UNSEEN, S.PFL, S.TRAIN, S.SUMMARY, f"{S.ZERO_FLOW}/{S.SEEN}", f"{S.ZERO_FLOW}/{S.UNSEEN}"}


def _assert_results_first(sections: list[str]) -> None:
    """Every section of the run's workings (per-client series, bytes, participation, time) is a ``zz/`` one, after
    every result section."""
    detail = [i for i, name in enumerate(sections) if name.startswith(f"{S.MLFLOW_DETAIL}/")]
    assert detail and not any(n.split("/")[0] in S.DETAIL_FAMILIES for n in sections), sections  # no old names
    assert {f"{S.MLFLOW_DETAIL}/{S.COMM}", f"{S.MLFLOW_DETAIL}/{S.CLIENT}/{TINY_FIRST_CLIENT}"} <= set(sections)
    assert max(i for i, n in enumerate(sections) if n in RESULT_SECTIONS) < min(detail), sections


TINY_FIRST_CLIENT = "dair_v2x/yizhuang02"  # a client of conftest's tiny config


def test_a_trials_chart_view_opens_on_its_results(store, mlflow_ui, tmp_path):
    """A trial run's chart view (its *Model metrics* tab, which MLflow 3.18 sorts by section name, case-sensitively,
    and no shared view reaches): the personalised and seen results come first, then the other results; each
    client's series and the bytes (``zz/client/...``, ``zz/comm...``) after all of them."""
    browser = _chromium()
    if browser is None:
        pytest.skip("chromium is not installed (Debian: apt-get install -y chromium; .ci/run installs it)")
    run_id = store.runs["fedavg"][0]
    page = _page_text(browser, f"{mlflow_ui}/{S.ui_run_charts_path(store.exp_id, run_id)}", tmp_path,
                      window="1600,20000")
    sections = _chart_sections(page)
    assert sections[:2] == [S.PFL, S.SEEN] and sections.index(S.SEEN) < sections.index(S.UNSEEN), sections
    _assert_results_first(sections)


def test_the_sweeps_chart_view_opens_on_seen_and_unseen(store, mlflow_ui, tmp_path):
    """The sweep's view (``actors.runs_view``) in the experiment's chart view: its sections in the view's order,
    seen, unseen, then the personalised results, the zero-flow reference, ...; the run's workings after them."""
    from actors.runs_view import CHART_SECTIONS, save_runs_view

    browser = _chromium()
    if browser is None:
        pytest.skip("chromium is not installed (Debian: apt-get install -y chromium; .ci/run installs it)")
    key = save_runs_view(store.uri, store.exp_id, "mm", ["fl.algorithm"])
    page = _page_text(browser, f"{mlflow_ui}/{S.ui_runs_path(store.exp_id, key, charts=True)}", tmp_path,
                      window="1600,20000")
    sections = _chart_sections(page)
    assert "Error loading shared view state" not in page
    assert sections[:3] == [S.SEEN, S.UNSEEN, S.PFL] and sections[:len(CHART_SECTIONS)] == list(CHART_SECTIONS), sections
    _assert_results_first(sections)
