"""The fused set-abstraction layer against the textbook PointNet++ computation.

:class:`NeighbourhoodMLP` evaluates its first linear map per point and fuses the last
BatchNorm + ReLU + max-pool; the reference below groups, concatenates, applies Linear,
``nn.BatchNorm1d`` and ReLU to every neighbour and max-pools, as the published networks do.
"""
from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F

from fedrsu import ops
from fedrsu.backbones.layers import NeighbourhoodMLP


def reference(layer: NeighbourhoodMLP, xyz, feat, centres, idx, centre_feat):
    x = ops.group(xyz, centres, idx, feat)
    x = torch.cat([x, centre_feat.unsqueeze(2).expand(-1, -1, idx.shape[-1], -1)], -1)
    for dense in layer.mlp:
        y = F.linear(x, dense.linear.weight, dense.linear.bias)
        y = dense.norm(y.reshape(-1, y.shape[-1])).view(y.shape)
        x = F.relu(y) if dense.act == "relu" else y
    return x.max(2).values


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


def test_published_first_layers_compute_the_same_model_with_more_flops():
    """The switch the throughput bench counts FLOPs with: same outputs and gradients, the published work."""
    from torch.utils.flop_counter import FlopCounterMode

    from fedrsu.backbones import build_backbone
    from fedrsu.backbones.layers import use_published_first_layers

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
    use_published_first_layers(model)
    published, published_grads, published_flops = run()
    torch.testing.assert_close(published, fused, rtol=1e-4, atol=1e-5)
    for a, b in zip(published_grads, fused_grads):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5)
    assert published_flops > 1.2 * fused_flops
    use_published_first_layers(model, published=False)
    assert run()[2] == fused_flops


def test_neighbour_max_pool_matches_torch_max_values_rows_and_gradient():
    from fedrsu.backbones.layers import max_over_neighbours, max_with_rows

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
