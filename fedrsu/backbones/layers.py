"""PointNet++-style building blocks shared by the backbones (channel-last point features)."""
from __future__ import annotations

import torch
from torch import nn

from fedrsu import ops


class SharedMLP(nn.Module):
    """Per-point(-per-neighbour) 1x1 convolutions with BatchNorm and ReLU."""

    def __init__(self, in_ch: int, widths: list[int] | tuple[int, ...], dims: int = 2, last_act: bool = True):
        super().__init__()
        conv, bn = (nn.Conv2d, nn.BatchNorm2d) if dims == 2 else (nn.Conv1d, nn.BatchNorm1d)
        layers: list[nn.Module] = []
        for i, w in enumerate(widths):
            layers.append(conv(in_ch, w, 1, bias=False))
            layers.append(bn(w))
            if last_act or i < len(widths) - 1:
                layers.append(nn.ReLU(inplace=True))
            in_ch = w
        self.net = nn.Sequential(*layers)
        self.out_ch = in_ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def group_and_pool(mlp: SharedMLP, centres: torch.Tensor, xyz: torch.Tensor, feat: torch.Tensor | None, idx: torch.Tensor) -> torch.Tensor:
    """Group neighbours ``idx`` (B, M, k) of ``centres`` -> MLP on [dxyz, feat] -> max over k -> (B, M, C)."""
    rel = ops.gather(xyz, idx) - centres.unsqueeze(2)
    grouped = rel if feat is None else torch.cat([rel, ops.gather(feat, idx)], -1)
    out = mlp(grouped.permute(0, 3, 1, 2))  # (B, C, M, k)
    return out.max(-1).values.transpose(1, 2)


class SetAbstraction(nn.Module):
    """Sample ``npoint`` centres (a prefix of the input order), group ``k`` neighbours, MLP, max-pool."""

    def __init__(self, fraction: float, k: int, in_ch: int, widths: list[int]):
        super().__init__()
        self.fraction, self.k = fraction, k
        self.mlp = SharedMLP(in_ch + 3, widths)
        self.out_ch = self.mlp.out_ch

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor | None, n_full: int) -> tuple[torch.Tensor, torch.Tensor]:
        m = max(1, min(xyz.shape[1], int(round(n_full * self.fraction))))
        centres = xyz[:, :m]
        idx = ops.knn(centres, xyz, min(self.k, xyz.shape[1]))
        return centres, group_and_pool(self.mlp, centres, xyz, feat, idx)


class FlowEmbedding(nn.Module):
    """FlowNet3D flow embedding: kNN of pc1 points in pc2, MLP on [dxyz, f2, f1], max-pool."""

    def __init__(self, k: int, ch: int, widths: list[int]):
        super().__init__()
        self.k = k
        self.mlp = SharedMLP(3 + 2 * ch, widths)
        self.out_ch = self.mlp.out_ch

    def forward(self, xyz1, feat1, xyz2, feat2) -> torch.Tensor:
        idx = ops.knn(xyz1, xyz2, min(self.k, xyz2.shape[1]))
        rel = ops.gather(xyz2, idx) - xyz1.unsqueeze(2)
        f1 = feat1.unsqueeze(2).expand(-1, -1, idx.shape[-1], -1)
        grouped = torch.cat([rel, ops.gather(feat2, idx), f1], -1)
        return self.mlp(grouped.permute(0, 3, 1, 2)).max(-1).values.transpose(1, 2)


class SetUpConv(nn.Module):
    """FlowNet3D set up-conv: group coarse features around fine points, MLP, max, concat skip, MLP."""

    def __init__(self, k: int, coarse_ch: int, skip_ch: int, widths1: list[int], widths2: list[int]):
        super().__init__()
        self.k = k
        self.mlp1 = SharedMLP(coarse_ch + 3, widths1) if widths1 else None
        mid = self.mlp1.out_ch if self.mlp1 else coarse_ch + 3
        self.mlp2 = SharedMLP(mid + skip_ch, widths2, dims=1)
        self.out_ch = self.mlp2.out_ch

    def forward(self, fine_xyz, fine_feat, coarse_xyz, coarse_feat) -> torch.Tensor:
        idx = ops.knn(fine_xyz, coarse_xyz, min(self.k, coarse_xyz.shape[1]))
        rel = ops.gather(coarse_xyz, idx) - fine_xyz.unsqueeze(2)
        grouped = torch.cat([rel, ops.gather(coarse_feat, idx)], -1).permute(0, 3, 1, 2)
        pooled = (self.mlp1(grouped) if self.mlp1 else grouped).max(-1).values  # (B, C, M)
        x = torch.cat([pooled, fine_feat.transpose(1, 2)], 1)
        return self.mlp2(x).transpose(1, 2)
