"""``python -m dashboards.predict``: a model trained for one round in process, saved as a run saves it
(``model/global.npz`` beside ``config.yaml``), applied to a synthetic ``.npz`` pair, a converted
shard entry, a run in a real MLflow store and the real Argoverse 2 pair; bad input gives one line."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import tiny_config
from fedrsu.common import tracking_schema as S
from fedrsu.data.pairs import ScenePair
from fedrsu.data.shards import write_shard
from fedrsu.data.training.batching import sample_pair
from fedrsu.runs.in_process import in_process_experiment
from dashboards.predict import main, sample_for_model

AV2_PAIR = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "av2_sceneflow_val_pair" / "av2_pair_derived.npz"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict:
    """One round of FedAvg on the tiny config; its weights and config laid out as a run's artifacts."""
    cfg = tiny_config(fl={"rounds": 1})
    exp = in_process_experiment(cfg)
    try:
        exp.run()
        params = exp.state.params
    finally:
        exp.close()
    run_dir = tmp_path_factory.mktemp("run")
    weights = run_dir / S.model_artifact(S.GLOBAL_MODEL)  # model/global.npz, as TrialRun.log_final writes it
    weights.parent.mkdir(parents=True)
    np.savez_compressed(weights, **{k: np.asarray(v) for k, v in params.items()})
    config = run_dir / S.CONFIG_ARTIFACT
    config.write_text(yaml.safe_dump(cfg.to_dict()))
    return {"cfg": cfg, "params": params, "weights": weights, "config": config}


def synthetic_pair(n1: int = 700, n2: int = 650, seed: int = 1) -> ScenePair:
    rng = np.random.default_rng(seed)
    pc1 = rng.uniform([-20, -20, -2], [20, 20, 2], (n1, 3)).astype(np.float32)
    flow = np.zeros((n1, 3), np.float32)
    flow[: n1 // 5] = [0.8, 0.1, 0.0]  # a fifth of the points move
    pc2 = np.concatenate([(pc1 + flow)[:n2]]).astype(np.float32)
    return ScenePair("synthetic_0", pc1, pc2, flow=flow)


def run(capsys, *argv) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_the_sample_is_the_evaluations_sample():
    """The predict sample draws exactly what evaluation's sample_pair draws (same points, same centre)."""
    pair = synthetic_pair()
    pair.tracked1 = np.arange(len(pair.pc1)) % 3 == 0
    pair.tracked2 = np.arange(len(pair.pc2)) % 4 == 0
    for share in (0.0, 0.5):
        ours = sample_for_model(pair, 128, seed=7, tracked_share=share)
        theirs = sample_pair(pair, 128, np.random.default_rng(7), share)
        for key in ("pc1", "pc2", "flow"):
            np.testing.assert_array_equal(ours[key], theirs[key])
        np.testing.assert_allclose(ours["pc1"] + ours["centre"], pair.pc1[ours["idx1"]], atol=1e-5)


def test_synthetic_npz_pair_with_ground_truth(trained, tmp_path, capsys):
    pair = synthetic_pair()
    path = tmp_path / "pair.npz"
    np.savez(path, pc1=pair.pc1, pc2=pair.pc2, flow=pair.flow)
    out_dir = tmp_path / "out"
    rc, out, err = run(capsys, trained["weights"], path, "--out-dir", out_dir, "--device", "cpu")
    assert rc == 0, err
    assert "config " + str(trained["config"]) in out  # found beside the weights, as in a run's artifacts
    assert "256 sampled per cloud" in out  # the model's data.num_points
    lines = out.splitlines()
    model_row = next(l for l in lines if l.startswith("model "))
    zero_row = next(l for l in lines if l.startswith("zero flow"))
    assert len(model_row.split()) == 1 + 8 and len(zero_row.split()) == 2 + 8  # all points and moving points
    zero = [float(v) for v in zero_row.split()[2:]]
    flow = np.load(out_dir / "pair_flow.npz")
    gt = flow["flow"]
    moving = np.linalg.norm(gt, axis=1) >= 0.05
    assert zero[0] == pytest.approx(np.linalg.norm(gt, axis=1).mean(), abs=1e-4)  # zero flow's epe3d: mean motion
    assert zero[4] == pytest.approx(0.8062, abs=1e-3)  # on the moving points: |(0.8, 0.1, 0)|
    assert f"moving points ({int(moving.sum())})" in out
    assert flow["flow_pred"].shape == (256, 3) and np.isfinite(flow["flow_pred"]).all()
    np.testing.assert_allclose(flow["pc1"], pair.pc1[flow["idx1"]], atol=1e-5)
    np.testing.assert_array_equal(gt, pair.flow[flow["idx1"]])
    assert (out_dir / "pair_flow.png").read_bytes()[:8] == PNG_MAGIC


def test_shard_entry_without_ground_truth_and_points(trained, tmp_path, capsys):
    pairs = [synthetic_pair(seed=s) for s in (1, 2, 3)]
    for i, p in enumerate(pairs):
        p.pair_id = f"pair_{i}"
    shard = write_shard(tmp_path / "c" / "test.parquet", pairs, client="dair_v2x/yizhuang02", split="test")
    out_dir = tmp_path / "out"
    rc, out, err = run(capsys, trained["weights"], shard, "--pair-id", "pair_2", "--points", "64",
                       "--config", trained["config"], "--out-dir", out_dir)
    assert rc == 0, err
    assert "row 2 (pair pair_2 of dair_v2x/yizhuang02/test)" in out and "64 sampled per cloud" in out
    assert "zero flow" in out  # shards of test splits carry ground truth
    got = np.load(out_dir / "pair_2_flow.npz")
    np.testing.assert_allclose(got["pc1"], pairs[2].pc1[got["idx1"]], atol=1e-5)
    assert got["flow_pred"].shape == (64, 3)
    # a train-split pair has no labels: no metrics, still the flow and the picture
    pairs[0].flow = None
    train = write_shard(tmp_path / "c" / "train.parquet", pairs[:1], client="dair_v2x/yizhuang02", split="train")
    rc, out, err = run(capsys, trained["weights"], train, "--row", "0", "--out-dir", out_dir)
    assert rc == 0, err
    assert "no ground-truth flow" in out and "zero flow" not in out
    assert (out_dir / "pair_0_flow.png").read_bytes()[:8] == PNG_MAGIC
    assert "flow" not in np.load(out_dir / "pair_0_flow.npz").files


def test_rsusf_npy_sample(trained, tmp_path, capsys):
    pair = synthetic_pair()
    path = tmp_path / "000123.npy"
    np.save(path, {"pc1": pair.pc1, "pc2": pair.pc2, "flow": pair.flow}, allow_pickle=True)
    rc, out, err = run(capsys, trained["weights"], path, "--out-dir", tmp_path / "out")
    assert rc == 0, err
    assert "RSU-SF sample, with ground truth" in out and "zero flow" in out
    assert (tmp_path / "out" / "000123_flow.npz").is_file()


def test_a_run_in_a_real_mlflow_store(trained, tmp_path, capsys, monkeypatch):
    """``runs:/<id>/model`` of a run that logged its model as TrialRun.log_final does (the MLflow
    PyTorch model where there is one, else model/global.npz), and a local file with ``--run``."""
    pytest.importorskip("mlflow")
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    from actors.tracking import TrialRun, prepare_experiment, start_parent_run

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    exp_id = prepare_experiment(uri, "predict-test", tmp_path / "artifacts")
    parent = start_parent_run(uri, exp_id, "sweep", {}, {})
    trial = TrialRun(uri, exp_id, parent, "trial", {}, {})
    trial.log_dict(trained["cfg"].to_dict(), S.CONFIG_ARTIFACT)
    trial.log_final({S.ROUND: 1}, {S.GLOBAL_MODEL: trained["params"]})
    trial.finish()
    pair = synthetic_pair()
    path = tmp_path / "pair.npz"
    np.savez(path, pc1=pair.pc1, pc2=pair.pc2, flow=pair.flow)
    rc, out, err = run(capsys, f"runs:/{trial.run_id}/model", path, "--tracking-uri", uri, "--out-dir", tmp_path / "a")
    assert rc == 0, err
    assert "zero flow" in out
    by_uri = np.load(tmp_path / "a" / "pair_flow.npz")["flow_pred"]
    rc, out, err = run(capsys, trained["weights"], path, "--run", trial.run_id, "--tracking-uri", uri,
                       "--out-dir", tmp_path / "b")
    assert rc == 0, err
    assert f"config of run {trial.run_id}" in out
    np.testing.assert_allclose(np.load(tmp_path / "b" / "pair_flow.npz")["flow_pred"], by_uri, atol=1e-5)
    # an MLflow PyTorch model of the same weights, loaded by mlflow.pytorch.load_model
    import mlflow
    import mlflow.pytorch

    from fedrsu.common import params as P
    from fedrsu.sceneflow.model import build_model

    module = build_model(trained["cfg"])
    P.set_params(module, trained["params"])
    mlflow.set_tracking_uri(uri)
    try:
        with mlflow.start_run(experiment_id=exp_id) as logged:
            mlflow.pytorch.log_model(module.eval(), name="model", serialization_format="pickle")
            mlflow.log_dict(trained["cfg"].to_dict(), S.CONFIG_ARTIFACT)
    finally:
        mlflow.set_tracking_uri(None)  # also unsets $MLFLOW_TRACKING_URI, which set_tracking_uri sets
    rc, out, err = run(capsys, f"runs:/{logged.info.run_id}/model", path, "--tracking-uri", uri, "--out-dir", tmp_path / "d")
    assert rc == 0, err
    assert "(MLflow PyTorch model, config of run" in out
    np.testing.assert_allclose(np.load(tmp_path / "d" / "pair_flow.npz")["flow_pred"], by_uri, atol=1e-5)
    rc, out, err = run(capsys, "runs:/0123456789abcdef/model", path, "--tracking-uri", uri, "--out-dir", tmp_path / "c")
    assert rc == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    assert "MLFLOW_TRACKING_URI" not in os.environ  # the CLI left MLflow's global tracking URI as it was


@pytest.mark.skipif(not AV2_PAIR.is_file(), reason=f"the real Argoverse 2 pair is not at {AV2_PAIR}")
def test_real_argoverse2_pair(trained, tmp_path, capsys):
    out_dir = tmp_path / "out"
    rc, out, err = run(capsys, trained["weights"], AV2_PAIR, "--out-dir", out_dir)
    assert rc == 0, err
    print(out)  # shown with -s: the output on the real pair
    assert "pc1 99229 points, pc2 99466 points" in out
    assert "moving: the pair's 'dynamic' mask" in out  # a moving sensor: the pair's own moving points
    got = np.load(out_dir / "av2_pair_derived_flow.npz")
    z = np.load(AV2_PAIR)
    np.testing.assert_array_equal(got["flow"], z["flow"][got["idx1"]])
    np.testing.assert_array_equal(got["dynamic"], z["dynamic"][got["idx1"]])
    assert np.isfinite(got["flow_pred"]).all() and got["flow_pred"].shape == (256, 3)
    assert (out_dir / "av2_pair_derived_flow.png").read_bytes()[:8] == PNG_MAGIC


def _one_error_line(rc: int, err: str, *needles: str) -> None:
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "internal error" not in lines[0], err
    for needle in needles:
        assert needle in lines[0], err


def test_bad_inputs_give_one_error_line(trained, tmp_path, capsys):
    out_dir = tmp_path / "out"
    pair = synthetic_pair()
    good = tmp_path / "pair.npz"
    np.savez(good, pc1=pair.pc1, pc2=pair.pc2)
    rc, _, err = run(capsys, trained["weights"], tmp_path / "nope.npz", "--out-dir", out_dir)
    _one_error_line(rc, err, "nope.npz", "check the path")
    no_pc1 = tmp_path / "no_pc1.npz"
    np.savez(no_pc1, points=pair.pc1, pc2=pair.pc2)
    rc, _, err = run(capsys, trained["weights"], no_pc1, "--out-dir", out_dir)
    _one_error_line(rc, err, "no 'pc1'", "it has: pc2, points")
    rc, _, err = run(capsys, tmp_path / "missing.npz", good, "--config", trained["config"], "--out-dir", out_dir)
    _one_error_line(rc, err, "missing.npz")
    # weights of another backbone: the tiny config's flownet3d rebuilt as pointpwc
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(trained["cfg"].with_overrides({"model.backbone": "pointpwc"}).to_dict()))
    rc, _, err = run(capsys, trained["weights"], good, "--config", other, "--out-dir", out_dir)
    _one_error_line(rc, err, "do not fit the backbone pointpwc/tiny", "--config")
    # the right keys with another size
    params = dict(np.load(trained["weights"]))
    key = next(k for k, v in params.items() if v.ndim >= 2)
    params[key] = np.zeros(params[key].shape[:-1] + (params[key].shape[-1] + 1,), params[key].dtype)
    resized = tmp_path / "resized.npz"
    np.savez(resized, **params)
    rc, _, err = run(capsys, resized, good, "--config", trained["config"], "--out-dir", out_dir)
    _one_error_line(rc, err, "of another shape", key)
    lone = tmp_path / "lone" / "global.npz"  # a weights file with no config anywhere near it
    lone.parent.mkdir()
    lone.write_bytes(trained["weights"].read_bytes())
    rc, _, err = run(capsys, lone, good, "--out-dir", out_dir)
    _one_error_line(rc, err, "needs the config")
    rc, _, err = run(capsys, trained["weights"], good, "--row", "1", "--out-dir", out_dir)
    _one_error_line(rc, err, "--row")
    not_npz = tmp_path / "broken.npz"
    not_npz.write_text("not a zip")
    rc, _, err = run(capsys, trained["weights"], not_npz, "--out-dir", out_dir)
    _one_error_line(rc, err, "not a readable .npz")
    assert not out_dir.exists() or not any(out_dir.iterdir())  # nothing was written


def test_points_are_bounded_by_the_pairs_size(trained, tmp_path, capsys):
    """The probe's ``--points 1000000`` on a small pair (sampled with replacement hundreds of times over) is
    refused before the model runs: at most 16 x the pair's larger cloud; the config's data.num_points too."""
    pair = synthetic_pair(n1=40, n2=30)
    small = tmp_path / "small.npz"
    np.savez(small, pc1=pair.pc1, pc2=pair.pc2, flow=pair.flow)
    out_dir = tmp_path / "out"
    rc, _, err = run(capsys, trained["weights"], small, "--points", "1000000", "--out-dir", out_dir)
    assert rc == 2 and err == ("error: 1,000,000 points per cloud is more than 16 x the pair's 40 (pc1 40, pc2 30), "
                               "--points 1000000 (give --points 640 or fewer)\n")
    rc, _, err = run(capsys, trained["weights"], small, "--no-figure", "--out-dir", out_dir)  # the model's 256 <= 640
    assert rc == 0, err
    tiny = tmp_path / "tiny.npz"
    np.savez(tiny, pc1=pair.pc1[:10], pc2=pair.pc2[:10])
    rc, _, err = run(capsys, trained["weights"], tiny, "--out-dir", out_dir)
    assert rc == 2 and err == ("error: 256 points per cloud is more than 16 x the pair's 10 (pc1 10, pc2 10), "
                               "data.num_points 256 of the model's config (give --points 160 or fewer)\n")
    rc, out, err = run(capsys, trained["weights"], tiny, "--points", "160", "--no-figure", "--out-dir", out_dir)
    assert rc == 0 and "160 sampled per cloud" in out, err
