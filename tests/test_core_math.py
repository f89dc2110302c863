"""Hand-computed checks of the spine's maths: metrics, the loss, FedAvg aggregation."""
import numpy as np
import pytest
import torch

from fedrsu.common import params as P
from fedrsu.fl.algorithm import ServerOptSpec, sample_weighted_mean
from fedrsu.sceneflow.backbones import build_backbone
from fedrsu.config import LossConfig, TrainConfig
from fedrsu.fl.wire import ClientUpdate
from fedrsu.sceneflow.losses import self_supervised_loss
from fedrsu.fl.metric_sums import MetricSums, union
from fedrsu.sceneflow.metrics import pair_metrics, point_metrics
from fedrsu.fl.server_opt import ServerOptimizer


def test_point_metrics_hand_case():
    gt = np.array([[1.0, 0, 0], [0, 0, 0], [0, 2.0, 0], [0, 0, 0]])
    pred = gt + np.array([[0.04, 0, 0], [0.2, 0, 0], [0, 0.15, 0], [0.0, 0.0, 0.5]])
    m = point_metrics(pred, gt)
    assert m["epe3d"] == pytest.approx((0.04 + 0.2 + 0.15 + 0.5) / 4)
    # accs: p0 (epe .04 < .05); p2 has rel .075 (not < .05) -> 1/4
    assert m["accs"] == pytest.approx(0.25)
    # accr: p0 and p2 (rel .075 < .1) -> 2/4
    assert m["accr"] == pytest.approx(0.5)
    # outliers: p1 (rel huge), p3 (epe .5) -> 2/4
    assert m["outliers"] == pytest.approx(0.5)


def test_dynamic_metrics_use_moving_points_only():
    gt = np.array([[1.0, 0, 0], [0, 0, 0]])
    pred = np.array([[1.0, 0, 0], [0.3, 0, 0]])
    m = pair_metrics(pred, gt)
    assert m["epe3d"] == pytest.approx(0.15) and m["epe3d_dyn"] == pytest.approx(0.0)
    assert m["accs_dyn"] == 1.0 and m["accs"] == 0.5


def test_union_weights_pairs_not_clients():
    a, b = MetricSums(), MetricSums()
    a.add({"epe3d": 1.0})
    b.add({"epe3d": 2.0})
    b.add({"epe3d": 4.0})
    assert union([a, b]).means()["epe3d"] == pytest.approx(7 / 3)
    assert MetricSums.from_dict(union([a, b]).to_dict()).num_pairs == 3


def test_loss_falls_when_a_tiny_model_overfits_one_pair():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    pc1 = torch.from_numpy(rng.uniform(-5, 5, (1, 256, 3)).astype(np.float32))
    pc2 = pc1 + torch.tensor([0.3, -0.2, 0.0])
    model = build_backbone("flownet3d", "tiny")
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    cfg = LossConfig()
    losses = []
    for _ in range(60):
        loss, _ = self_supervised_loss(pc1, pc2, model(pc1, pc2), cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0]


def test_chamfer_is_zero_for_the_true_rigid_flow_and_weighted_by_static_probability():
    pc1 = torch.randn(1, 128, 3)
    flow = torch.full((1, 128, 3), 0.5)
    pc2 = pc1 + flow
    loss, parts = self_supervised_loss(pc1, pc2, [flow], LossConfig())
    assert parts["chamfer"] == pytest.approx(0.0, abs=1e-10) and float(loss) == pytest.approx(0.0, abs=1e-10)
    zero = torch.zeros_like(flow)
    _, plain = self_supervised_loss(pc1, pc2, [zero], LossConfig())
    s = torch.zeros(1, 128)
    _, weighted = self_supervised_loss(pc1, pc2, [zero], LossConfig(), static_prob=s)
    assert plain["chamfer"] > 0 and weighted["chamfer"] == pytest.approx(0.0)


def _update(cid, n, values):
    return ClientUpdate(client_id=cid, params={"w": np.array(values, np.float32), "bn.num_batches_tracked": np.array(n, np.int64)},
                        num_samples=n, steps=1, loss=0.0)


def test_fedavg_aggregation_hand_computed():
    ups = [_update("a", 1, [1.0, 2.0]), _update("b", 3, [5.0, -2.0])]
    agg = sample_weighted_mean(ups, {})
    assert np.allclose(agg["w"], [(1 * 1 + 3 * 5) / 4, (1 * 2 + 3 * -2) / 4])
    assert agg["bn.num_batches_tracked"] == 2  # rint((1*1 + 3*3) / 4) = rint(2.5) = 2
    old = {"w": np.array([0.0, 0.0], np.float32), "bn.num_batches_tracked": np.array(0, np.int64)}
    new = ServerOptimizer(ServerOptSpec(), old, trainable={"w"}).step(old, agg)
    assert np.allclose(new["w"], [4.0, -1.0])
    # SGD(lr=1) on the pseudo-gradient (w - avg) is the same average
    sgd = ServerOptimizer(ServerOptSpec(name="sgd", lr=1.0, momentum=1e-12), old, trainable={"w"}).step(old, agg)
    assert np.allclose(sgd["w"], new["w"], atol=1e-6)


def test_params_helpers_do_not_mutate_inputs():
    a = {"w": np.ones(3, np.float32)}
    a["w"].setflags(write=False)  # like a zero-copy view from Ray's object store
    model = torch.nn.Linear(3, 1, bias=False)
    P.set_params(model, {"weight": np.ones((1, 3), np.float32)})
    assert torch.equal(model.weight.data, torch.ones(1, 3))
    avg = P.weighted_average([a, {"w": np.zeros(3, np.float32)}], [1, 1])
    assert np.allclose(avg["w"], 0.5) and not a["w"].flags.writeable
    assert TrainConfig().lr == 4e-4
