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
