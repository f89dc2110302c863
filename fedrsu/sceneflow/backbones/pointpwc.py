"""PointPWC-Net (Wu, Wang, Li, Liu, Fuxin, "PointPWC-Net: Cost Volume on Point Clouds for
(Self-)Supervised Scene Flow Estimation", ECCV 2020).

Layer sizes of the published network (7,719,340 parameters in use; the original also
creates 2,944 never-applied BatchNorm parameters in its weight nets, left out here):
- feature pyramid shared by both clouds: 1x1 convs 3->32->32 (level 0, no sampling) and
  PointConv with downsampling to 2048 / 512 / 256 / 64 points (k16), each followed by
  1x1 convs, and coarse-to-fine "deconv" features (3-NN upsampling + 1x1 conv);
- cost volume per level (PointConvFlow, k32): MLP on ``[f1_i, f2_j, p2_j - p1_i]``,
  a point-to-patch sum weighted by a WeightNet(dxyz), then a patch-to-patch sum over
  the k32 neighbours in pc1, weighted by a second WeightNet;
- pc2 is warped backwards by the upsampled coarser flow (3-NN, weights 1/d);
- scene-flow estimator per level: 2x PointConv(k9, ->128, BatchNorm) + 1x1 convs
  [128, 64] + 1x1 conv to 3, clamped to +-200.
1x1 convs carry a bias and LeakyReLU(0.1), no BatchNorm (``use_bn=False``).

The model returns the finest (full-resolution) flow only, as FedRSU trains it.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from fedrsu.sceneflow import ops
from fedrsu.sceneflow.backbones.layers import MLP, Dense, NeighbourhoodMLP, level_sizes, norm_act, scaled
from fedrsu.sceneflow.backbones.registry import register_backbone

WEIGHTNET_HIDDEN = (8, 8)
CLAMP = 200.0


def conv1d(in_ch: int, out_ch: int) -> Dense:
    """PointPWC's ``Conv1d``: 1x1 conv with bias and LeakyReLU(0.1), no BatchNorm."""
    return Dense(in_ch, out_ch, bias=True, norm=False, act="leaky")


class WeightNet(MLP):
    """Continuous convolution weights from relative coordinates: 3 -> 8 -> 8 -> C, ReLU each."""

    def __init__(self, out_ch: int):
        super().__init__(3, [*WEIGHTNET_HIDDEN, out_ch], bias=True, norm=False, act="relu")


class PointConv(nn.Module):
    """PointConv (Wu et al. CVPR 2019): sum over k neighbours of ``[dxyz, f] (x) WeightNet(dxyz)``, then Linear."""

    def __init__(self, in_ch: int, out_ch: int, norm: bool, weight_ch: int = 16):
        super().__init__()
        self.weightnet = WeightNet(weight_ch)
        self.linear = nn.Linear(weight_ch * (in_ch + 3), out_ch)
        self.norm = nn.BatchNorm1d(out_ch) if norm else None
        self.out_ch = out_ch

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor, centres: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        grouped = ops.group(xyz, centres, idx, feat)  # (B, M, k, 3 + C)
        weights = self.weightnet(grouped[..., :3])  # (B, M, k, W)
        x = (grouped.transpose(-1, -2) @ weights).flatten(-2)  # (B, M, (3 + C) * W)
        return norm_act(self.linear(x), self.norm, "leaky")


class CostVolume(nn.Module):
    """PointConvFlow: point-to-patch then patch-to-patch cost aggregation (k neighbours)."""

    def __init__(self, k: int, ch1: int, ch2: int, widths: Sequence[int]):
        super().__init__()
        self.k = k
        self.mlp = NeighbourhoodMLP(ch2, widths, ctr_ch=ch1, bias=True, norm=False, act="leaky", pool=None)
        self.weightnet1 = WeightNet(self.mlp.out_ch)
        self.weightnet2 = WeightNet(self.mlp.out_ch)
        self.out_ch = self.mlp.out_ch

    def forward(self, xyz1: torch.Tensor, xyz2: torch.Tensor, f1: torch.Tensor, f2: torch.Tensor) -> torch.Tensor:
        idx = ops.knn(xyz1, xyz2, min(self.k, xyz2.shape[1]))
        cost = self.mlp(xyz2, f2, xyz1, idx, centre_feat=f1)
        point_to_patch = (self.weightnet1(ops.group(xyz2, xyz1, idx)) * cost).sum(2)
        idx1 = ops.knn(xyz1, xyz1, min(self.k, xyz1.shape[1]))
        return (self.weightnet2(ops.group(xyz1, xyz1, idx1)) * ops.gather(point_to_patch, idx1)).sum(2)


class FlowEstimator(nn.Module):
    """Scene-flow estimator of one level: 2x PointConv(k9, BN) + 1x1 convs + linear flow head."""

    def __init__(self, feat_ch: int, cost_ch: int, flow_ch: int, channels: Sequence[int], widths: Sequence[int], k: int = 9):
        super().__init__()
        self.k = k
        self.pointconvs = nn.ModuleList()
        last = feat_ch + cost_ch + flow_ch
        for ch in channels:
            self.pointconvs.append(PointConv(last, ch, norm=True))
            last = ch
        self.mlp = nn.Sequential(*[conv1d(a, b) for a, b in zip([last, *widths[:-1]], widths)])
        self.fc = nn.Linear(widths[-1], 3)
        self.out_ch = widths[-1]

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor, cost: torch.Tensor, flow: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([feat, cost] if flow is None else [feat, cost, flow], -1)
        idx = ops.knn(xyz, xyz, min(self.k, xyz.shape[1]))
        for pc in self.pointconvs:
            x = pc(xyz, x, xyz, idx)
        x = self.mlp(x)
        return x, self.fc(x).clamp(-CLAMP, CLAMP)


def warp_backwards(xyz1: torch.Tensor, xyz2: torch.Tensor, flow1: torch.Tensor) -> torch.Tensor:
    """Move pc2 towards pc1: subtract from each pc2 point the flow interpolated at it from pc1 + flow1."""
    return xyz2 - ops.three_nn_interpolate(xyz2, xyz1 + flow1, flow1)


@register_backbone(
    "pointpwc",
    presets={
        "paper": {},
        "tiny": {"width": 0.25, "levels": (1 / 4, 1 / 16, 1 / 32, 1 / 128), "sampling": "random"},
    },
    paper="Wu et al., PointPWC-Net: Cost Volume on Point Clouds for (Self-)Supervised Scene Flow Estimation, ECCV 2020",
    published_parameters=7_722_284,
)
class PointPWCNet(nn.Module):
    head_prefixes = ("estimator0.",)

    def __init__(self, width: float = 1.0, levels: Sequence[int | float] = (2048, 512, 256, 64), sampling: str = "fps",
                 feat_k: int = 16, flow_k: int = 32):
        super().__init__()
        if len(levels) != 4:
            raise ValueError("PointPWC-Net needs 4 sampling levels")
        c = lambda x: scaled([x], width)[0]  # noqa: E731
        self.levels, self.sampling, self.feat_k = tuple(levels), ops.check_sampling(sampling), feat_k
        self.level0 = nn.Sequential(conv1d(3, c(32)), conv1d(c(32), c(32)))
        self.level0_2 = conv1d(c(32), c(64))
        self.down = nn.ModuleList([PointConv(c(64), c(64), norm=False), PointConv(c(128), c(128), norm=False),
                                   PointConv(c(256), c(256), norm=False), PointConv(c(512), c(256), norm=False)])
        self.post = nn.ModuleList([nn.Sequential(conv1d(c(64), c(64)), conv1d(c(64), c(128))),
                                   nn.Sequential(conv1d(c(128), c(128)), conv1d(c(128), c(256))),
                                   nn.Sequential(conv1d(c(256), c(256)), conv1d(c(256), c(512)))])
        self.deconv = nn.ModuleList([conv1d(c(64), c(32)), conv1d(c(128), c(32)), conv1d(c(256), c(64)), conv1d(c(256), c(64))])
        feat = [c(32), c(64), c(128), c(256)]  # f0..f3
        ctx = [feat[i] + self.deconv[i].out_ch for i in range(4)]  # concatenated features for the cost volumes
        cost_w = [[c(32)] * 2, [c(64)] * 2, [c(128)] * 2, [c(256)] * 2]
        self.cost = nn.ModuleList([CostVolume(flow_k, ctx[i], ctx[i], cost_w[i]) for i in range(4)])
        est_w = [c(64)]
        self.estimator3 = FlowEstimator(feat[3], cost_w[3][-1], 0, [c(128)] * 2, [c(128), *est_w])
        self.estimator2 = FlowEstimator(feat[2] + est_w[0], cost_w[2][-1], 3, [c(128)] * 2, [c(128), *est_w])
        self.estimator1 = FlowEstimator(feat[1] + est_w[0], cost_w[1][-1], 3, [c(128)] * 2, [c(128), *est_w])
        self.estimator0 = FlowEstimator(feat[0] + est_w[0], cost_w[0][-1], 3, [c(128)] * 2, [c(128), *est_w])

    def _pyramid(self, pc: torch.Tensor, order: torch.Tensor, sizes: list[int]):
        f0 = self.level0(pc)
        xyz, feats = [pc], [f0]
        prev_xyz, prev_feat = pc, self.level0_2(f0)
        l_xyz = ops.gather(pc, order)
        for i, down in enumerate(self.down):
            centres = l_xyz[:, : sizes[i]]
            f = down(prev_xyz, prev_feat, centres, ops.knn(centres, prev_xyz, min(self.feat_k, prev_xyz.shape[1])))
            xyz.append(centres)
            feats.append(f)
            prev_xyz, prev_feat = centres, (self.post[i](f) if i < 3 else f)
        # coarse-to-fine context: each level's features with the next level's, upsampled
        ctx = [torch.cat([feats[i], self.deconv[i](ops.three_nn_interpolate(xyz[i], xyz[i + 1], feats[i + 1]))], -1)
               for i in range(4)]
        return xyz[:4], feats[:4], ctx

    def forward(self, pc1: torch.Tensor, pc2: torch.Tensor) -> list[torch.Tensor]:
        B = pc1.shape[0]
        sizes = level_sizes(pc1.shape[1], self.levels)
        orders = ops.sample_order(torch.cat([pc1, pc2]), sizes[0], self.sampling, self.training)
        xyz1, feat1, ctx1 = self._pyramid(pc1, orders[:B], sizes)
        xyz2, _, ctx2 = self._pyramid(pc2, orders[B:], sizes)
        estimators = [self.estimator0, self.estimator1, self.estimator2, self.estimator3]
        feat, flow = estimators[3](xyz1[3], feat1[3], self.cost[3](xyz1[3], xyz2[3], ctx1[3], ctx2[3]))
        for i in (2, 1, 0):
            up_flow = ops.three_nn_interpolate(xyz1[i], xyz1[i + 1], flow)
            warped2 = warp_backwards(xyz1[i], xyz2[i], up_flow)
            cost = self.cost[i](xyz1[i], warped2, ctx1[i], ctx2[i])
            up_feat = ops.three_nn_interpolate(xyz1[i], xyz1[i + 1], feat)
            feat, flow = estimators[i](xyz1[i], torch.cat([feat1[i], up_feat], -1), cost, up_flow)
        return [flow]
