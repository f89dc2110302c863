"""FlowStep3D (Kittenplon, Eldar, Raviv, "FlowStep3D: Model Unrolling for Self-Supervised
Scene Flow Estimation", CVPR 2021), the default backbone of FedRSU (paper Sec. III-A).

Structure (about 688k parameters at ``paper`` size; set abstractions group by kNN):
- local encoder: SA N/2 k32 [32,32,32], SA N/4 k32 [64,64,64] on both clouds;
- global encoder on the N/4 level: SA N/8 k32 [128]x3, N/16 k24 [128]x3, N/32 k16 [256]x3;
- global correlation unit: all-to-all cosine correlation at N/32 with a 10 m support and a
  learnable temperature exp(theta) + 0.03 gives a soft-correspondence flow, which is
  propagated to N/4 through SA k16 [32,32,64] and SA k16 [64,64,128];
- flow0 regressor SA k32 [128]x3 + Linear(128, 3): the coarse flow F1, upsampled to N;
- local update unit, unrolled: re-encode the warped pc1 (same sampling order), a local
  flow embedding (k = ``loc_flow_nn`` of warped pc1 in pc2, neighbours beyond
  ``loc_flow_rad`` replaced by the nearest), a GRU whose gates are SA k4 [128] without
  normalisation, and the flow regressor (2x SA k32 [128]x3 + Linear) giving
  dF / (k_decay * i + 1). Positions are detached between iterations.

The model returns every prediction: ``iters`` flows, the coarse one first. The personal
head for FedPer/FedRep is ``flow_regressor`` (FedRSU's choice). The BatchNorm layers
that the original creates but never applies (``use_act=False``) are left out.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from fedrsu.sceneflow import ops
from fedrsu.sceneflow.backbones.layers import FlowEmbedding, SetAbstraction, level_sizes, scaled
from fedrsu.sceneflow.backbones.registry import register_backbone

LEVELS = (1 / 2, 1 / 4, 1 / 8, 1 / 16, 1 / 32)
SUPPORT_SQ = 10.0**2  # global correlation support: pairs closer than 10 m


class GlobalCorrelation(nn.Module):
    """All-to-all cosine correlation (FLOT-style) at the coarsest level, propagated to N/4."""

    def __init__(self, w):
        super().__init__()
        self.epsilon = nn.Parameter(torch.zeros(1))
        self.sa1 = SetAbstraction(16, 3, w(32, 32, 64))
        self.sa2 = SetAbstraction(16, self.sa1.out_ch, w(64, 64, 128))
        self.out_ch = self.sa2.out_ch

    def coarse_flow(self, p1: torch.Tensor, p2: torch.Tensor, f1: torch.Tensor, f2: torch.Tensor) -> torch.Tensor:
        eps = torch.exp(self.epsilon) + 0.03
        support = (((p1.unsqueeze(2) - p2.unsqueeze(1)) ** 2).sum(-1) < SUPPORT_SQ).to(p1.dtype)
        f1 = f1 / torch.sqrt((f1 * f1).sum(-1, keepdim=True) + 1e-8)
        f2 = f2 / torch.sqrt((f2 * f2).sum(-1, keepdim=True) + 1e-8)
        corr = torch.exp(-(1.0 - f1 @ f2.transpose(1, 2)) / eps) * support
        return (corr @ p2) / (corr.sum(-1, keepdim=True) + 1e-8) - p1

    def forward(self, levels1: list[torch.Tensor], p2: torch.Tensor, f1: torch.Tensor, f2: torch.Tensor) -> torch.Tensor:
        l2, g1, g2, g3 = levels1  # pc1 at N/4, N/8, N/16, N/32
        flow = self.coarse_flow(g3, p2, f1, f2)
        up = ops.three_nn_interpolate(g2, g3, flow)
        c2 = self.sa1(g2, up, g2)
        c1 = self.sa2(g1, ops.three_nn_interpolate(g1, g2, c2), g1)
        return ops.three_nn_interpolate(l2, g1, c1)


class FlowRegressor(nn.Module):
    """Set abstractions on the N/4 level followed by Linear(C, 3)."""

    def __init__(self, in_ch: int, w, blocks: int):
        super().__init__()
        self.sas = nn.ModuleList()
        for _ in range(blocks):
            self.sas.append(SetAbstraction(32, in_ch, w(128, 128, 128)))
            in_ch = self.sas[-1].out_ch
        self.fc = nn.Linear(in_ch, 3)

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        for sa in self.sas:
            feat = sa(xyz, feat, xyz, idx[..., : sa.k])
        return self.fc(feat)


class GRU(nn.Module):
    """Convolutional GRU whose gates are set abstractions (k=4, one linear layer, no norm)."""

    def __init__(self, hidden: int, inp: int):
        super().__init__()
        self.convz = SetAbstraction(4, hidden + inp, [hidden], norm=False, act=None)
        self.convr = SetAbstraction(4, hidden + inp, [hidden], norm=False, act=None)
        self.convq = SetAbstraction(4, hidden + inp, [hidden], norm=False, act=None)

    def forward(self, h: torch.Tensor, x: torch.Tensor, xyz: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        idx = idx[..., :4]
        hx = torch.cat([h, x], -1)
        z = torch.sigmoid(self.convz(xyz, hx, xyz, idx))
        r = torch.sigmoid(self.convr(xyz, hx, xyz, idx))
        q = torch.tanh(self.convq(xyz, torch.cat([r * h, x], -1), xyz, idx))
        return (1 - z) * h + z * q


@register_backbone(
    "flowstep3d",
    presets={
        "paper": {},
        "tiny": {"width": 0.25, "iters": 2, "sampling": "random"},
    },
    paper="Kittenplon et al., FlowStep3D: Model Unrolling for Self-Supervised Scene Flow Estimation, CVPR 2021",
    published_parameters=689_239,
)
class FlowStep3D(nn.Module):
    head_prefixes = ("flow_regressor.",)

    def __init__(self, width: float = 1.0, iters: int = 4, loc_flow_nn: int = 8, loc_flow_rad: float = 1.5,
                 k_decay_fact: float = 1.0, sampling: str = "fps", levels: Sequence[float] = LEVELS):
        super().__init__()
        if iters < 1 or len(levels) != 5:
            raise ValueError("FlowStep3D needs iters >= 1 and 5 sampling levels")
        w = lambda *c: scaled(c, width)  # noqa: E731
        self.iters, self.k_decay_fact, self.levels = iters, k_decay_fact, tuple(levels)
        self.sampling = ops.check_sampling(sampling)
        self.loc_sa1 = SetAbstraction(32, 3, w(32, 32, 32))
        self.loc_sa2 = SetAbstraction(32, self.loc_sa1.out_ch, w(64, 64, 64))
        c_loc = self.loc_sa2.out_ch
        self.glob_sa1 = SetAbstraction(32, c_loc, w(128, 128, 128))
        self.glob_sa2 = SetAbstraction(24, self.glob_sa1.out_ch, w(128, 128, 128))
        self.glob_sa3 = SetAbstraction(16, self.glob_sa2.out_ch, w(256, 256, 256))
        self.global_corr = GlobalCorrelation(w)
        self.flow0_regressor = FlowRegressor(self.global_corr.out_ch, w, blocks=1)
        self.h0_sa1 = SetAbstraction(8, c_loc, w(128, 128, 128))
        hidden = w(128)[0]
        self.h0_sa2 = SetAbstraction(8, self.h0_sa1.out_ch, [hidden], norm=False, act=None)
        self.local_corr = FlowEmbedding(loc_flow_nn, c_loc, w(128, 128, 128), radius=loc_flow_rad)
        self.flow_conv1 = SetAbstraction(16, 3, w(32, 32, 32))
        self.flow_conv2 = SetAbstraction(8, self.flow_conv1.out_ch, w(16, 16, 16))
        x_ch = c_loc + self.local_corr.out_ch + self.flow_conv2.out_ch + 3
        self.gru = GRU(hidden, x_ch)
        self.flow_regressor = FlowRegressor(hidden, w, blocks=2)

    def _encode_local(self, pc: torch.Tensor, order: torch.Tensor, n2: int) -> tuple[torch.Tensor, torch.Tensor]:
        l1 = ops.gather(pc, order)
        f1 = self.loc_sa1(pc, pc, l1)
        l2 = l1[:, :n2]
        return l2, self.loc_sa2(l1, f1, l2)

    def _encode_global(self, l2: torch.Tensor, f: torch.Tensor, sizes: list[int]) -> tuple[list[torch.Tensor], torch.Tensor]:
        g1, g2, g3 = l2[:, : sizes[2]], l2[:, : sizes[3]], l2[:, : sizes[4]]
        f = self.glob_sa1(l2, f, g1)
        f = self.glob_sa2(g1, f, g2)
        return [l2, g1, g2, g3], self.glob_sa3(g2, f, g3)

    def forward(self, pc1: torch.Tensor, pc2: torch.Tensor) -> list[torch.Tensor]:
        B, N, _ = pc1.shape
        sizes = level_sizes(N, self.levels)
        orders = ops.sample_order(torch.cat([pc1, pc2]), sizes[0], self.sampling, self.training)
        order1, order2 = orders[:B], orders[B:]
        l2, feat1 = self._encode_local(pc1, order1, sizes[1])
        l2_2, feat2 = self._encode_local(pc2, order2, sizes[1])
        levels1, glob1 = self._encode_global(l2, feat1, sizes)
        levels2, glob2 = self._encode_global(l2_2, feat2, sizes)
        corr_feats = self.global_corr(levels1, levels2[3], glob1, glob2)

        nbr = ops.knn(l2, l2, min(32, l2.shape[1]))  # every same-level SA below uses a prefix of these
        up_idx, up_w = ops.three_nn_weights(pc1, l2)
        flow_lr = self.flow0_regressor(l2, corr_feats, nbr)
        flow = ops.interpolate(flow_lr, up_idx, up_w)
        flows = [flow]
        h = torch.tanh(self.h0_sa2(l2, self.h0_sa1(l2, feat1, l2, nbr[..., :8]), l2, nbr[..., :8]))
        warped, warped_lr = (pc1 + flow).detach(), (l2 + flow_lr).detach()
        for it in range(self.iters - 1):
            flow_lr = warped_lr - l2
            w_l2, w_feat = self._encode_local(warped, order1, sizes[1])
            corr = self.local_corr(w_l2, w_feat, l2_2, feat2)
            ff = self.flow_conv1(l2, flow_lr, l2, nbr[..., :16])
            ff = self.flow_conv2(l2, ff, l2, nbr[..., :8])
            h = self.gru(h, torch.cat([w_feat, corr, ff, flow_lr], -1), l2, nbr)
            delta = self.flow_regressor(l2, h, nbr) / (self.k_decay_fact * it + 1)
            warped_lr = warped_lr + delta
            warped = warped + ops.interpolate(delta, up_idx, up_w)
            flows.append(warped - pc1)
            warped, warped_lr = warped.detach(), warped_lr.detach()
        return flows
