"""Loss variants against brute-force formulas written out here (values and gradients)."""
import pytest
import torch

from fedrsu.config import LossConfig
from fedrsu.common.configtools import ConfigError
from fedrsu.sceneflow.losses import chamfer_loss, default_iteration_weights, self_supervised_loss, supervised_epe_loss
from single_thread import one_torch_thread  # noqa: F401  (autouse fixture)


def _clouds(seed=0, b=2, n=120, m=140):
    g = torch.Generator().manual_seed(seed)
    pc1 = torch.randn(b, n, 3, generator=g) * 2
    pc2 = torch.randn(b, m, 3, generator=g) * 2
    flow = torch.randn(b, n, 3, generator=g) * 0.3
    return pc1, pc2, flow


def _d2(a, b):
    return ((a.unsqueeze(2) - b.unsqueeze(1)) ** 2).sum(-1)


def _brute_chamfer(pred, target, w, variant):
    d2 = _d2(pred, target)
    fwd2, bwd2 = d2.min(2).values, d2.min(1).values
    if variant == "paper":
        return (fwd2 * (1 if w is None else w)).mean(1).mean()
    if variant == "bidirectional":
        return ((fwd2 * (1 if w is None else w)).mean(1) + bwd2.mean(1)).mean()
    if variant == "pointpwc":
        return ((fwd2 * (1 if w is None else w)).sum(1) + bwd2.sum(1)).mean()
    fwd, bwd = fwd2.sqrt(), bwd2.sqrt()  # reference: unsquared
    if w is not None:
        return ((fwd * w).sum(1) / w.sum(1)).mean()
    return (fwd.mean(1) + bwd.mean(1)).mean()


@pytest.mark.parametrize("variant", ["paper", "bidirectional", "reference", "pointpwc"])
@pytest.mark.parametrize("weighted", [False, True])
def test_chamfer_variants_equal_the_dense_formula_with_gradient(variant, weighted):
    pc1, pc2, flow = _clouds(1)
    w = torch.rand(pc1.shape[:2], generator=torch.Generator().manual_seed(5)) if weighted else None
    f1 = flow.clone().requires_grad_()
    got = chamfer_loss(pc1 + f1, pc2, w, variant)
    got.backward()
    f2 = flow.clone().requires_grad_()
    expected = _brute_chamfer(pc1 + f2, pc2, w, variant)
    expected.backward()
    assert float(got.detach()) == pytest.approx(float(expected.detach()), rel=1e-5)
    assert torch.allclose(f1.grad, f2.grad, atol=1e-6, rtol=1e-4)


def test_static_weighting_uses_s_or_one_minus_s():
    pc1, pc2, flow = _clouds(2)
    s = torch.rand(pc1.shape[:2], generator=torch.Generator().manual_seed(6))
    _, static = self_supervised_loss(pc1, pc2, [flow], LossConfig(), static_prob=s)
    _, dynamic = self_supervised_loss(pc1, pc2, [flow], LossConfig(static_weighting="dynamic"), static_prob=s)
    pred = pc1 + flow
    assert static["chamfer"] == pytest.approx(float(_brute_chamfer(pred, pc2, s, "paper")), rel=1e-5)
    assert dynamic["chamfer"] == pytest.approx(float(_brute_chamfer(pred, pc2, 1 - s, "paper")), rel=1e-5)


def _knn_idx(pc, k):
    return _d2(pc, pc).topk(k, dim=-1, largest=False).indices


def _take(x, idx):
    return torch.stack([x[b][idx[b]] for b in range(len(x))])


def test_eq2_smoothness_with_and_without_radius():
    pc1, pc2, flow = _clouds(3)
    idx = _knn_idx(pc1, 9)[..., 1:]  # 8 nearest, self excluded
    diff = flow.unsqueeze(2) - _take(flow, idx)
    expected = (diff ** 2).sum(-1).mean()
    _, parts = self_supervised_loss(pc1, pc2, [flow], LossConfig(smooth_k=8))
    assert parts["smoothness"] == pytest.approx(float(expected), rel=1e-5)
    far = _d2(pc1, pc1).gather(2, idx).sqrt() > 1.0
    expected_r = ((diff ** 2).sum(-1) * (~far)).mean()
    _, parts_r = self_supervised_loss(pc1, pc2, [flow], LossConfig(smooth_k=8, smooth_radius=1.0))
    assert parts_r["smoothness"] == pytest.approx(float(expected_r), rel=1e-5)


def test_reference_smoothness_is_l1_knn_plus_ball_query():
    pc1, pc2, flow = _clouds(4, n=150)
    cfg = LossConfig(smoothness="reference", ref_knn_k=16, ref_knn_radius=0.8, ref_knn_weight=3.0,
                     ref_ball_k=12, ref_ball_radius=1.2, ref_ball_weight=1.0)
    d2 = _d2(pc1, pc1)
    idx = d2.topk(16, dim=-1, largest=False).indices
    self_idx = torch.arange(150).view(1, 150, 1)
    idx = torch.where(d2.gather(2, idx).sqrt() > 0.8, self_idx, idx)
    knn_term = (flow.unsqueeze(2) - _take(flow, idx)).abs().sum(-1).mean()
    cand = torch.where(d2 < 1.2 ** 2, torch.arange(150), 150).sort(-1).values[..., :12]
    ball = torch.where(cand < 150, cand, cand[..., :1])
    ball_term = (flow.unsqueeze(2) - _take(flow, ball)).abs().sum(-1).mean()
    _, parts = self_supervised_loss(pc1, pc2, [flow], cfg)
    assert parts["smoothness"] == pytest.approx(float(3.0 * knn_term + ball_term), rel=1e-5)


def test_pointpwc_smoothness_and_laplacian():
    pc1, pc2, flow = _clouds(5)
    idx = _knn_idx(pc1, 9)
    norms = (flow.unsqueeze(2) - _take(flow, idx)).norm(dim=-1)
    expected = (norms.sum(-1) / 8).sum(-1).mean()
    cfg = LossConfig(smoothness="pointpwc", beta_lap=0.3)
    _, parts = self_supervised_loss(pc1, pc2, [flow], cfg)
    assert parts["smoothness"] == pytest.approx(float(expected), rel=1e-4)
    # Laplacian written out: pc1's 10-NN applied to the warped cloud vs pc2's Laplacian at 5-NN
    warped = pc1 + flow
    lap_w = (_take(warped, _knn_idx(pc1, 10)) - warped.unsqueeze(2)).sum(2) / 9
    lap2 = (_take(pc2, _knn_idx(pc2, 10)) - pc2.unsqueeze(2)).sum(2) / 9
    d2 = _d2(warped, pc2)
    nn5 = d2.topk(5, dim=-1, largest=False)
    w = 1.0 / (nn5.values + 1e-8)
    w = w / w.sum(-1, keepdim=True)
    lap_t = (_take(lap2, nn5.indices) * w.unsqueeze(-1)).sum(2)
    assert parts["laplacian"] == pytest.approx(float(((lap_t - lap_w) ** 2).sum(-1).mean()), rel=1e-4)


def test_laplacian_vanishes_for_the_true_rigid_motion():
    pc1, _, _ = _clouds(6)
    shift = torch.tensor([0.5, -0.3, 0.1])
    pc2 = pc1 + shift
    cfg = LossConfig(beta_lap=1.0)
    _, exact = self_supervised_loss(pc1, pc2, [shift.expand_as(pc1)], cfg)
    _, wrong = self_supervised_loss(pc1, pc2, [0.2 * pc1], cfg)
    assert exact["laplacian"] < 1e-8 and wrong["laplacian"] > 1e-3


def test_iteration_weights_default_and_sum():
    assert default_iteration_weights(1) == (1.0,)
    assert default_iteration_weights(4) == (0.5, 0.3, 0.3, 0.3)
    pc1, pc2, flow = _clouds(7)
    flows = [flow, flow * 0.5, flow * 0.1]
    cfg = LossConfig()
    total, _ = self_supervised_loss(pc1, pc2, flows, cfg)
    singles = [float(self_supervised_loss(pc1, pc2, [f], cfg)[0]) for f in flows]
    assert float(total) == pytest.approx(0.5 * singles[0] + 0.3 * singles[1] + 0.3 * singles[2], rel=1e-5)
    custom, _ = self_supervised_loss(pc1, pc2, flows, LossConfig(iteration_weights=(0.0, 0.0, 2.0)))
    assert float(custom) == pytest.approx(2 * singles[2], rel=1e-5)
    with pytest.raises(ValueError, match="3 predictions"):
        self_supervised_loss(pc1, pc2, flows, LossConfig(iteration_weights=(1.0, 1.0)))


def test_supervised_epe_loss_is_the_weighted_mean_end_point_error():
    _, _, gt = _clouds(9)
    off = torch.zeros_like(gt)
    off[..., 2] = 0.5  # every end point 0.5 m off
    flows = [gt + off, gt.clone().requires_grad_(True)]
    loss = supervised_epe_loss(flows, gt, LossConfig())
    assert float(loss) == pytest.approx(0.5 * 0.5 + 0.3 * 0.0, rel=1e-6)
    wrong = (gt + off).requires_grad_(True)
    supervised_epe_loss([wrong], gt, LossConfig()).backward()  # d/df mean ||f - gt|| = unit vectors / (B N)
    assert torch.allclose(wrong.grad[..., 2], torch.full_like(gt[..., 0], 1 / gt[..., 0].numel()))
    with pytest.raises(ValueError, match="2 predictions"):
        supervised_epe_loss(flows, gt, LossConfig(iteration_weights=(1.0,)))


def test_paper_loss_weights_terms_with_beta():
    pc1, pc2, flow = _clouds(8)
    loss, parts = self_supervised_loss(pc1, pc2, [flow], LossConfig())
    assert float(loss) == pytest.approx(0.75 * parts["chamfer"] + 0.25 * parts["smoothness"], rel=1e-5)


@pytest.mark.parametrize("key,value", [("chamfer", "l1"), ("smoothness", "ball"), ("static_weighting", "both"),
                                       ("ref_ball_radius", 0.0), ("beta_lap", -1.0), ("smooth_k", 0)])
def test_bad_loss_settings_name_the_key(key, value):
    with pytest.raises(ConfigError) as err:
        LossConfig(**{key: value})
    assert err.value.key == f"loss.{key}"
