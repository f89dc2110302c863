"""FlowNet3D (Liu, Qi, Guibas, CVPR 2019), the set-conv / flow-embedding / set-upconv network.

Layer sizes follow the published model (FedRSU's PyTorch port): SA1 1024 pts k16
[32,32,64], SA2 256 k16 [64,64,128], flow embedding k64 [128,128,128], SA3 64 k8
[128,128,256], SA4 16 k8 [256,256,512], three set up-convs (k8), feature propagation
[256,256] and a 256->128->3 head. Sampling levels are fractions of the input size (the
published 1024/256/64/16 of 4096), taken as prefixes of the (already random) point order.
"""
from __future__ import annotations

import torch
from torch import nn

from fedrsu import ops
from fedrsu.backbones.layers import FlowEmbedding, SetAbstraction, SetUpConv, SharedMLP
from fedrsu.backbones.registry import register_backbone


def _w(widths: list[int], scale: float) -> list[int]:
    return [max(4, int(round(w * scale))) for w in widths]


@register_backbone(
    "flownet3d",
    presets={"paper": {"width": 1.0}, "tiny": {"width": 0.25}},
    paper="Liu et al., FlowNet3D: Learning Scene Flow in 3D Point Clouds, CVPR 2019",
)
class FlowNet3D(nn.Module):
    head_prefixes = ("head.",)

    def __init__(self, width: float = 1.0, fractions: tuple[float, ...] = (1 / 4, 1 / 16, 1 / 64, 1 / 256), fe_k: int = 64):
        super().__init__()
        f1, f2, f3, f4 = fractions
        self.sa1 = SetAbstraction(f1, 16, 3, _w([32, 32, 64], width))
        self.sa2 = SetAbstraction(f2, 16, self.sa1.out_ch, _w([64, 64, 128], width))
        c2 = self.sa2.out_ch
        self.fe = FlowEmbedding(fe_k, c2, _w([128, 128, 128], width))
        self.sa3 = SetAbstraction(f3, 8, self.fe.out_ch, _w([128, 128, 256], width))
        self.sa4 = SetAbstraction(f4, 8, self.sa3.out_ch, _w([256, 256, 512], width))
        self.su1 = SetUpConv(8, self.sa4.out_ch, self.sa3.out_ch, [], _w([256, 256], width))
        self.su2 = SetUpConv(8, self.su1.out_ch, c2 + self.fe.out_ch, _w([128, 128, 256], width), _w([256], width))
        self.su3 = SetUpConv(8, self.su2.out_ch, self.sa1.out_ch, _w([128, 128, 256], width), _w([256], width))
        self.fp = SharedMLP(self.su3.out_ch + 3, _w([256, 256], width), dims=1)
        mid = _w([128], width)[0]
        self.head = nn.Sequential(nn.Conv1d(self.fp.out_ch, mid, 1, bias=False), nn.BatchNorm1d(mid), nn.ReLU(inplace=True), nn.Conv1d(mid, 3, 1))

    def forward(self, pc1: torch.Tensor, pc2: torch.Tensor) -> list[torch.Tensor]:
        n = pc1.shape[1]
        l1_xyz1, l1_f1 = self.sa1(pc1, pc1, n)
        l2_xyz1, l2_f1 = self.sa2(l1_xyz1, l1_f1, n)
        l1_xyz2, l1_f2 = self.sa1(pc2, pc2, n)
        l2_xyz2, l2_f2 = self.sa2(l1_xyz2, l1_f2, n)
        emb = self.fe(l2_xyz1, l2_f1, l2_xyz2, l2_f2)
        l3_xyz, l3_f = self.sa3(l2_xyz1, emb, n)
        l4_xyz, l4_f = self.sa4(l3_xyz, l3_f, n)
        u3 = self.su1(l3_xyz, l3_f, l4_xyz, l4_f)
        u2 = self.su2(l2_xyz1, torch.cat([l2_f1, emb], -1), l3_xyz, u3)
        u1 = self.su3(l1_xyz1, l1_f1, l2_xyz1, u2)
        u0 = ops.three_nn_interpolate(pc1, l1_xyz1, u1)
        x = self.fp(torch.cat([u0, pc1], -1).transpose(1, 2))
        return [self.head(x).transpose(1, 2)]
