"""Self-supervised scene-flow losses (FedRSU paper, Sec. III-B), kept outside the backbones.

- Chamfer, Eq. (1): sum over predicted points p~_a of s_a * min_b ||p~_a - p_b||^2, where
  s_a is the per-point static probability from camera optical flow (multi-modal loss) or 1
  (single-modal). We average instead of summing so the scale does not depend on N.
- Smoothness, Eq. (2): mean over the k nearest neighbours N(p_a) of ||f_a - f_k||^2.
- Total, Eq. (3): beta_ch * L_ch + beta_reg * L_reg (0.75 / 0.25 in the paper).

Variants: ``chamfer="paper"`` is one-directional as in Eq. (1); ``"bidirectional"``
adds the target->prediction term, as FlowStep3D's Chamfer does.
"""
from __future__ import annotations

import torch

from fedrsu import ops
from fedrsu.config import LossConfig

CHAMFER_VARIANTS = ("paper", "bidirectional")
SMOOTHNESS_VARIANTS = ("knn",)


def chamfer_loss(pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None, variant: str = "paper") -> torch.Tensor:
    """Chamfer loss between predicted points (B, N, 3) and target cloud (B, M, 3)."""
    if variant not in CHAMFER_VARIANTS:
        raise ValueError(f"unknown chamfer variant '{variant}'; known: {CHAMFER_VARIANTS}")
    d_fwd = ops.nearest_distance(pred, target, squared=True)  # (B, N)
    fwd = (d_fwd * weights).mean(-1) if weights is not None else d_fwd.mean(-1)
    if variant == "bidirectional":
        fwd = fwd + ops.nearest_distance(target, pred, squared=True).mean(-1)
    return fwd.mean()


def smoothness_loss(pc1: torch.Tensor, flow: torch.Tensor, k: int, neighbours: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. (2): mean over points of the mean squared flow difference to the k nearest neighbours."""
    if neighbours is None:
        neighbours = ops.knn(pc1, pc1, min(k + 1, pc1.shape[1]))[..., 1:]  # drop self
    diff = flow.unsqueeze(2) - ops.gather(flow, neighbours)
    return (diff * diff).sum(-1).mean()


def self_supervised_loss(
    pc1: torch.Tensor,
    pc2: torch.Tensor,
    flows: list[torch.Tensor],
    cfg: LossConfig,
    static_prob: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Eq. (3) summed over the model's predictions with ``cfg.iteration_weights``."""
    weights = cfg.iteration_weights or tuple(1.0 for _ in flows)
    if len(weights) != len(flows):
        raise ValueError(f"loss.iteration_weights has {len(weights)} entries but the model returned {len(flows)} predictions")
    neighbours = ops.knn(pc1, pc1, min(cfg.smooth_k + 1, pc1.shape[1]))[..., 1:]
    total = pc1.new_zeros(())
    ch_sum = reg_sum = 0.0
    for w, flow in zip(weights, flows):
        ch = chamfer_loss(pc1 + flow, pc2, static_prob, cfg.chamfer)
        reg = smoothness_loss(pc1, flow, cfg.smooth_k, neighbours)
        total = total + w * (cfg.beta_ch * ch + cfg.beta_reg * reg)
        ch_sum += float(ch.detach())
        reg_sum += float(reg.detach())
    return total, {"chamfer": ch_sum / len(flows), "smoothness": reg_sum / len(flows)}
