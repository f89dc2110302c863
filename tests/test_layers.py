"""The fused set-abstraction kernels against the library's textbook PointNet++ computation.

:class:`NeighbourhoodMLP` (``fused=True``, the default) evaluates its first linear map per point
and fuses the last BatchNorm + ReLU + max-pool; its textbook path (``fused=False``,
:meth:`NeighbourhoodMLP.textbook`) groups, concatenates, applies Linear, ``nn.BatchNorm1d`` and
ReLU to every neighbour and max-pools, as the published networks do. Both must compute the same
outputs, gradients and running statistics from the same parameters.
"""
from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F

from fedrsu.sceneflow import ops
from fedrsu.sceneflow.backbones.layers import NeighbourhoodMLP, use_fused_kernels


def reference(layer: NeighbourhoodMLP, xyz, feat, centres, idx, centre_feat):
    """The layer's textbook path, reached through the switch (``layer`` is switched in place)."""
    use_fused_kernels(layer, False)
    return layer(xyz, feat, centres, idx, centre_feat)


def test_textbook_path_is_the_published_computation():
    """The library's textbook path against the formula written out here (group, concatenate,
    Linear, BatchNorm1d over every neighbour, ReLU, max over neighbours)."""
    torch.manual_seed(0)
    layer = NeighbourhoodMLP(6, [16, 12], ctr_ch=4, bias=True, fused=False)
    written = copy.deepcopy(layer)
    xyz, feat, centres, idx, centre_feat = inputs(5)
    x = ops.group(xyz, centres, idx, feat)
    x = torch.cat([x, centre_feat.unsqueeze(2).expand(-1, -1, idx.shape[-1], -1)], -1)
    for dense in written.mlp:
        y = F.linear(x, dense.linear.weight, dense.linear.bias)
        x = F.relu(dense.norm(y.reshape(-1, y.shape[-1])).view(y.shape))
    torch.testing.assert_close(layer(xyz, feat, centres, idx, centre_feat), x.max(2).values, rtol=0, atol=0)


def inputs(seed: int):
    g = torch.Generator().manual_seed(seed)
    xyz = torch.randn(2, 64, 3, generator=g) * 5 + 20  # LiDAR-like offsets
    feat = torch.randn(2, 64, 6, generator=g, requires_grad=True)
    centres = xyz[:, :16].clone()
    centre_feat = torch.randn(2, 16, 4, generator=g, requires_grad=True)
    idx = ops.knn(centres, xyz, 8)
    return xyz, feat, centres, idx, centre_feat


@pytest.mark.parametrize("negative_gamma", [False, True])
def test_fused_layer_matches_the_reference_in_training(negative_gamma):
    torch.manual_seed(0)
    fused = NeighbourhoodMLP(6, [16, 12], ctr_ch=4, bias=True)
    with torch.no_grad():
        for dense in fused.mlp:
            dense.norm.weight.uniform_(0.5, 1.5)
            dense.norm.bias.uniform_(-0.3, 0.3)
        if negative_gamma:  # a < 0 pools the minimum of the pre-norm values
            fused.mlp[-1].norm.weight[::2] *= -1
    ref = copy.deepcopy(fused)
    xyz, feat, centres, idx, centre_feat = inputs(1)
    out = fused(xyz, feat, centres, idx, centre_feat)
    expect = reference(ref, xyz, feat, centres, idx, centre_feat)
    torch.testing.assert_close(out, expect, rtol=1e-4, atol=1e-5)

    g = torch.randn_like(out)
    grads = torch.autograd.grad(out, [feat, centre_feat, *fused.parameters()], g)
    grads_ref = torch.autograd.grad(expect, [feat, centre_feat, *ref.parameters()], g)
    for a, b in zip(grads, grads_ref):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)
    for mine, theirs in zip(fused.mlp, ref.mlp):  # running statistics as nn.BatchNorm1d keeps them
        torch.testing.assert_close(mine.norm.running_mean, theirs.norm.running_mean)
        torch.testing.assert_close(mine.norm.running_var, theirs.norm.running_var)
        assert int(mine.norm.num_batches_tracked) == int(theirs.norm.num_batches_tracked) == 1


def test_fused_layer_matches_the_reference_in_evaluation_and_cumulative_momentum():
    torch.manual_seed(0)
    fused = NeighbourhoodMLP(6, [16, 12], ctr_ch=4)
    for dense in fused.mlp:
        dense.norm.momentum = None  # cumulative moving average
    ref = copy.deepcopy(fused)
    for seed in (2, 3):  # two training steps update the running averages
        args = inputs(seed)
        fused(*args)
        reference(ref, *args)
    torch.testing.assert_close(fused.mlp[-1].norm.running_var, ref.mlp[-1].norm.running_var)
    fused.eval(), ref.eval()
    args = inputs(4)
    torch.testing.assert_close(fused(*args), reference(ref, *args), rtol=1e-4, atol=1e-5)


def test_textbook_path_computes_the_same_model_with_more_flops():
    """The switch the throughput bench counts FLOPs with: same outputs and gradients, the published work."""
    from torch.utils.flop_counter import FlopCounterMode

    from fedrsu.sceneflow.backbones import build_backbone

    torch.manual_seed(0)
    model = build_backbone("flowstep3d", "tiny").eval()
    g = torch.Generator().manual_seed(1)
    pc1 = torch.randn(1, 256, 3, generator=g) * 5
    pc2 = pc1 + 0.1

    def run():
        model.zero_grad(set_to_none=True)
        with FlopCounterMode(display=False) as counter:
            out = model(pc1, pc2)[-1]
            out.square().sum().backward()
        return out.detach(), [p.grad.clone() for p in model.parameters() if p.grad is not None], counter.get_total_flops()

    fused, fused_grads, fused_flops = run()
    use_fused_kernels(model, False)
    published, published_grads, published_flops = run()
    torch.testing.assert_close(published, fused, rtol=1e-4, atol=1e-5)
    for a, b in zip(published_grads, fused_grads):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5)
    assert published_flops > 1.2 * fused_flops
    use_fused_kernels(model)
    assert run()[2] == fused_flops


@pytest.mark.parametrize("name", ["flownet3d", "flowstep3d", "pointpwc"])
def test_backbone_trains_the_same_with_fused_kernels_on_and_off(name):
    """One training-mode forward + backward of a whole backbone, built with ``fused=True`` and
    ``fused=False`` from the same weights: same flows, gradients and BatchNorm running statistics.

    In float64: the paths are the same function, but in float32 a tiny preset's coarse levels
    (a few points, so batch statistics of a handful of rows) magnify rounding to ~1e-3 in some
    gradients, while in float64 both agree to ~1e-11."""
    from fedrsu.sceneflow.backbones import build_backbone

    torch.manual_seed(0)
    fused = build_backbone(name, "tiny", fused=True).double().train()
    textbook = build_backbone(name, "tiny", fused=False).double().train()
    assert fused.state_dict().keys() == textbook.state_dict().keys()  # the weights are interchangeable
    textbook.load_state_dict(fused.state_dict())
    layers = [m for m in textbook.modules() if isinstance(m, NeighbourhoodMLP)]
    assert layers and not any(m.fused for m in layers)
    assert all(m.fused for m in fused.modules() if isinstance(m, NeighbourhoodMLP))
    g = torch.Generator().manual_seed(1)
    pc1 = torch.randn(2, 256, 3, generator=g, dtype=torch.float64) * 5
    pc2 = pc1 + torch.tensor([0.3, 0.1, 0.0], dtype=torch.float64) + 0.02 * torch.randn(2, 256, 3, generator=g,
                                                                                        dtype=torch.float64)

    def step(model):
        torch.manual_seed(2)  # the same random sampling order for both
        flows = model(pc1, pc2)
        (sum(f.square().mean() for f in flows)).backward()
        return [f.detach() for f in flows]

    for a, b in zip(step(fused), step(textbook), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)
    for (key, p), q in zip(fused.named_parameters(), textbook.parameters(), strict=True):
        assert (p.grad is None) == (q.grad is None), key
        if p.grad is not None:
            torch.testing.assert_close(p.grad, q.grad, rtol=1e-7, atol=1e-10, msg=lambda m: f"{key}: {m}")
    for (key, a), b in zip(fused.state_dict().items(), textbook.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10, msg=lambda m: f"{key}: {m}")


def test_fused_default_comes_from_the_environment(monkeypatch):
    from fedrsu.sceneflow.backbones import build_backbone

    monkeypatch.setenv("FEDRSU_FUSED", "0")
    assert not any(m.fused for m in build_backbone("flownet3d", "tiny").modules() if isinstance(m, NeighbourhoodMLP))
    assert all(m.fused for m in build_backbone("flownet3d", "tiny", fused=True).modules()
               if isinstance(m, NeighbourhoodMLP))  # an explicit option wins
    monkeypatch.delenv("FEDRSU_FUSED")
    assert all(m.fused for m in build_backbone("flownet3d", "tiny").modules() if isinstance(m, NeighbourhoodMLP))


def test_neighbour_max_pool_matches_torch_max_values_rows_and_gradient():
    from fedrsu.sceneflow.backbones.layers import max_over_neighbours, max_with_rows

    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 7, 5, 3, generator=g)
    x[0, 1, 3] = x[0, 1, 1]  # a duplicated neighbour (FlowEmbedding's radius replacement makes these)
    values, rows = max_with_rows(x)
    ref = x.max(2)
    assert torch.equal(values, ref.values)
    assert torch.equal(rows % 5, ref.indices) and torch.equal(rows // 5, torch.arange(7).view(1, 7, 1).expand_as(rows))
    a = x.clone().requires_grad_()
    b = x.clone().requires_grad_()
    w = torch.randn(2, 7, 3, generator=g)
    (max_over_neighbours(a) * w).sum().backward()
    (b.max(2).values * w).sum().backward()
    torch.testing.assert_close(a.grad.sum(2), b.grad.sum(2))  # same total per centre, one neighbour each
    assert int((a.grad != 0).sum()) == int((b.grad != 0).sum())
