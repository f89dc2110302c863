"""FlowNet3D (Liu, Qi, Guibas, "FlowNet3D: Learning Scene Flow in 3D Point Clouds", CVPR 2019).

Layer sizes of the PyTorch port that FedRSU uses (1,230,595 parameters): set conv SA1
1024 points r0.5 k16 [32,32,64], SA2 256 r1.0 k16 [64,64,128] (ball query, both clouds,
shared weights); flow embedding kNN 64 [128,128,128]; SA3 64 r2.0 k8 [128,128,256], SA4
16 r4.0 k8 [256,256,512]; set up-convs k8 ([] then [256,256]; [128,128,256] then [256];
[128,128,256] then [256]); feature propagation [256,256] (3-NN, with bias); head
Conv1d 256->128 + BN + ReLU, Conv1d 128->3. The input features are the coordinates.

Sampling levels are prefixes of one ordering per cloud (FPS in ``paper``, as the
published model; random in ``tiny``). The model returns one prediction (FedRSU repeats
it four times for its loss; here the loss weights a single prediction by 1).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from fedrsu.sceneflow import ops
from fedrsu.sceneflow.backbones.layers import MLP, FeaturePropagation, FlowEmbedding, NeighbourhoodMLP, SetAbstraction, level_sizes, scaled
from fedrsu.sceneflow.backbones.registry import register_backbone


class SetUpConv(nn.Module):
    """FlowNet3D set up-conv: group coarse features around fine points, MLP, max, concat skip, MLP."""

    def __init__(self, k: int, coarse_ch: int, skip_ch: int, widths1: Sequence[int], widths2: Sequence[int]):
        super().__init__()
        self.k = k
        self.group_mlp = NeighbourhoodMLP(coarse_ch, widths1)
        self.mlp = MLP(self.group_mlp.out_ch + skip_ch, widths2)
        self.out_ch = self.mlp.out_ch

    def forward(self, fine_xyz: torch.Tensor, fine_feat: torch.Tensor, coarse_xyz: torch.Tensor, coarse_feat: torch.Tensor
                ) -> torch.Tensor:
        idx = ops.knn(fine_xyz, coarse_xyz, min(self.k, coarse_xyz.shape[1]))
        pooled = self.group_mlp(coarse_xyz, coarse_feat, fine_xyz, idx)
        return self.mlp(torch.cat([pooled, fine_feat], -1))


@register_backbone(
    "flownet3d",
    presets={
        "paper": {},
        "tiny": {"width": 0.25, "levels": (1 / 4, 1 / 16, 1 / 64, 1 / 256), "sampling": "random"},
    },
    paper="Liu et al., FlowNet3D: Learning Scene Flow in 3D Point Clouds, CVPR 2019",
    published_parameters=1_230_595,
)
class FlowNet3D(nn.Module):
    head_prefixes = ("head.",)

    def __init__(self, width: float = 1.0, levels: Sequence[int | float] = (1024, 256, 64, 16), fe_k: int = 64,
                 sampling: str = "fps", radii: Sequence[float] = (0.5, 1.0, 2.0, 4.0)):
        super().__init__()
        if len(levels) != 4 or len(radii) != 4:
            raise ValueError("levels and radii need 4 entries (SA1..SA4)")
        w = lambda *c: scaled(c, width)  # noqa: E731
        self.levels, self.sampling = tuple(levels), ops.check_sampling(sampling)
        self.sa1 = SetAbstraction(16, 3, w(32, 32, 64), radius=radii[0])
        self.sa2 = SetAbstraction(16, self.sa1.out_ch, w(64, 64, 128), radius=radii[1])
        c2 = self.sa2.out_ch
        self.fe = FlowEmbedding(fe_k, c2, w(128, 128, 128))
        self.sa3 = SetAbstraction(8, self.fe.out_ch, w(128, 128, 256), radius=radii[2])
        self.sa4 = SetAbstraction(8, self.sa3.out_ch, w(256, 256, 512), radius=radii[3])
        self.su1 = SetUpConv(8, self.sa4.out_ch, self.sa3.out_ch, [], w(256, 256))
        self.su2 = SetUpConv(8, self.su1.out_ch, c2 + self.fe.out_ch, w(128, 128, 256), w(256))
        self.su3 = SetUpConv(8, self.su2.out_ch, self.sa1.out_ch, w(128, 128, 256), w(256))
        self.fp = FeaturePropagation(self.su3.out_ch, 3, w(256, 256))
        self.head = nn.Sequential(MLP(self.fp.out_ch, w(128)), nn.Linear(w(128)[0], 3))

    def _encode(self, pc: torch.Tensor, sizes: list[int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        l1_xyz = ops.gather(pc, ops.sample_order(pc, sizes[0], self.sampling, self.training))
        l1_f = self.sa1(pc, pc, l1_xyz)
        l2_xyz = l1_xyz[:, : sizes[1]]
        return l1_xyz, l1_f, l2_xyz, self.sa2(l1_xyz, l1_f, l2_xyz)

    def forward(self, pc1: torch.Tensor, pc2: torch.Tensor) -> list[torch.Tensor]:
        sizes = level_sizes(pc1.shape[1], self.levels)
        l1_xyz1, l1_f1, l2_xyz1, l2_f1 = self._encode(pc1, sizes)
        _, _, l2_xyz2, l2_f2 = self._encode(pc2, sizes)
        emb = self.fe(l2_xyz1, l2_f1, l2_xyz2, l2_f2)
        l3_xyz = l2_xyz1[:, : sizes[2]]
        l3_f = self.sa3(l2_xyz1, emb, l3_xyz)
        l4_xyz = l3_xyz[:, : sizes[3]]
        l4_f = self.sa4(l3_xyz, l3_f, l4_xyz)
        u3 = self.su1(l3_xyz, l3_f, l4_xyz, l4_f)
        u2 = self.su2(l2_xyz1, torch.cat([l2_f1, emb], -1), l3_xyz, u3)
        u1 = self.su3(l1_xyz1, l1_f1, l2_xyz1, u2)
        x = self.fp(pc1, l1_xyz1, u1, skip=pc1)
        return [self.head(x)]
