"""The real Argoverse 2 sweep pair with ground-truth flow (shared/realdata/av2_sceneflow_val_pair).

Metrics on it must equal an independent numpy computation, and every backbone must run on
the real cloud after sampling and centring. Skipped when the data is not on this machine.
"""
from pathlib import Path

import numpy as np
import pytest
import torch

from fedrsu.sceneflow import ops
from fedrsu.sceneflow.backbones import backbone_names, build_backbone
from fedrsu.sceneflow.baselines import NearestNeighbourFlow, ZeroFlow
from fedrsu.sceneflow.metrics import pair_metrics
from single_thread import one_torch_thread  # noqa: F401  (autouse fixture)

PAIR = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "av2_sceneflow_val_pair" / "av2_pair_derived.npz"
N = 4096


@pytest.fixture(scope="module")
def av2():
    if not PAIR.exists():
        pytest.skip(f"real Argoverse 2 pair not found at {PAIR}")
    z = np.load(PAIR)
    keep1 = ~z["is_ground1"] & (np.abs(z["pc1"][:, :2]) <= 50).all(1)  # AV2 evaluation region, non-ground
    keep2 = (np.abs(z["pc2"][:, :2]) <= 50).all(1) & (z["pc2"][:, 2] > z["pc1"][z["is_ground1"], 2].mean() + 0.3)
    rng = np.random.default_rng(0)
    i1 = rng.choice(np.flatnonzero(keep1), N, replace=False)
    i2 = rng.choice(np.flatnonzero(keep2), N, replace=False)
    pc1, pc2, _ = ops.centre_clouds(torch.from_numpy(z["pc1"][i1])[None], torch.from_numpy(z["pc2"][i2])[None])
    in_box = np.zeros(len(z["pc1"]), bool)
    in_box[z["pc1_in_box_idx"]] = True
    return {"pc1": pc1, "pc2": pc2, "flow": z["flow"][i1], "dynamic": z["dynamic"][i1], "tracked": in_box[i1]}


def _independent(pred: np.ndarray, gt: np.ndarray, sel: np.ndarray) -> dict[str, float]:
    p, g = pred[sel].astype(np.float64), gt[sel].astype(np.float64)
    err = np.sqrt(((p - g) ** 2).sum(1))
    gnorm = np.sqrt((g ** 2).sum(1))
    rel = err / (gnorm + 1e-10)
    return {"epe3d": err.mean(), "accs": np.mean((err < 0.05) | (rel < 0.05)),
            "accr": np.mean((err < 0.1) | (rel < 0.1)), "outliers": np.mean((err > 0.3) | (rel > 0.1))}


def test_metrics_on_real_flow_equal_an_independent_numpy_computation(av2):
    gt = av2["flow"]
    assert av2["dynamic"].sum() > 20  # the sample contains moving points
    rng = np.random.default_rng(1)
    predictions = {
        "zero": ZeroFlow()(av2["pc1"], av2["pc2"])[0][0].numpy(),
        "nearest_neighbour": NearestNeighbourFlow()(av2["pc1"], av2["pc2"])[0][0].numpy(),
        "noisy_truth": gt + rng.normal(0, 0.05, gt.shape).astype(np.float32),
    }
    for name, pred in predictions.items():
        m = pair_metrics(pred, gt, masks={"tracked": av2["tracked"]}, dynamic=av2["dynamic"])
        for suffix, sel in (("", np.ones(N, bool)), ("_dyn", av2["dynamic"]), ("_tracked", av2["tracked"])):
            for key, value in _independent(pred, gt, sel).items():
                assert m[key + suffix] == pytest.approx(value, rel=1e-9, abs=1e-12), (name, key + suffix)
    zero = pair_metrics(predictions["zero"], gt)
    assert zero["epe3d"] == pytest.approx(float(np.linalg.norm(gt.astype(np.float64), axis=1).mean()))
    noisy = pair_metrics(predictions["noisy_truth"], gt)
    assert noisy["epe3d"] < zero["epe3d"]


@pytest.mark.parametrize("name", backbone_names())
def test_every_tiny_backbone_runs_on_the_real_cloud(av2, name):
    torch.manual_seed(0)
    model = build_backbone(name, "tiny").eval()
    with torch.no_grad():
        flows = model(av2["pc1"][:, :2048], av2["pc2"][:, :2048])
    assert flows[-1].shape == (1, 2048, 3) and torch.isfinite(flows[-1]).all()


@pytest.mark.slow
@pytest.mark.parametrize("name", backbone_names())
def test_every_paper_backbone_runs_on_the_real_cloud_at_4096_points(av2, name):
    torch.manual_seed(0)
    model = build_backbone(name, "paper").eval()
    with torch.no_grad():
        flows = model(av2["pc1"], av2["pc2"])
    assert all(f.shape == (1, N, 3) and torch.isfinite(f).all() for f in flows)
