"""Self-supervised scene-flow losses (FedRSU paper Sec. III-B), kept outside the backbones.

With p~_a = p_a + f_a the predicted positions of pc1 and P the target cloud pc2:

Chamfer (``LossConfig.chamfer``):
- ``"paper"``, Eq. (1): s_a * min_b ||p~_a - p_b||^2, one direction, averaged over the
  points (the paper sums; the mean keeps the scale independent of N). s_a is the static
  probability from camera optical flow (multi-modal clients) or 1.
- ``"bidirectional"``: Eq. (1) plus the unweighted term from pc2 to the prediction.
- ``"reference"``: the FedRSU / FlowStep3D code (``unsup_l1_seq``): *unsquared* L2
  nearest distances in both directions, each averaged over points, summed. With static
  weights it becomes the code's WeightedChamferLoss: one direction, sum(w d) / sum(w).
- ``"pointpwc"``: PointPWC-Net: squared distances, both directions, summed over points.
The weight is s_a (``static_weighting="static"``, the paper's Eq. (1)) or 1 - s_a
(``"dynamic"``, what the FedRSU code passes to its weighted Chamfer).

Smoothness (``LossConfig.smoothness``), neighbourhoods from pc1 only (computed once):
- ``"knn"``, Eq. (2): mean over the ``smooth_k`` nearest neighbours (self excluded) of
  ||f_a - f_k||^2, averaged over points; with ``smooth_radius``, farther neighbours count
  as the point itself (they add 0), as in the reference code.
- ``"reference"``: FlowStep3D's ``ref_knn_weight`` * L1 over the ``ref_knn_k`` nearest
  (self included, beyond ``ref_knn_radius`` replaced by self) + ``ref_ball_weight`` * L1
  over the ball query (first ``ref_ball_k`` within ``ref_ball_radius``, padded).
- ``"pointpwc"``: sum over points of sum_j ||f_j - f_i||_2 / 8 over the 9 nearest (self incl.).

Laplacian (``beta_lap`` > 0; PointPWC-Net's curvature term): the discrete Laplacian
L(p) = sum_j (q_j - p) / (k - 1) over the ``lap_k`` nearest (self included) of the warped
pc1 (pc1's neighbourhoods) against pc2's Laplacian interpolated at the warped points
from its ``lap_interp_k`` nearest with weights 1 / (d^2 + 1e-8); squared difference,
averaged over points.

Supervised (:func:`supervised_epe_loss`, not part of the paper's training): the mean end-point
error ||f_a - f*_a||_2 per prediction with the same iteration weights, as FlowStep3D's and
PointPWC-Net's supervised training use it. fedrsu uses it only as an upper bound in
``bench/backbones.py``: what a backbone reaches in the same budget when labels are available.

Per prediction L_i = beta_ch * Chamfer + beta_reg * Smoothness + beta_lap * Laplacian
(Eq. (3); 0.75 / 0.25 in the paper) and the total is sum_i w_i L_i with
``iteration_weights`` w (default: :func:`default_iteration_weights`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from fedrsu.sceneflow import ops
from fedrsu.config import LossConfig

REFERENCE_ITERATION_WEIGHTS = (0.5, 0.3, 0.3, 0.3)  # FedRSU config/example.yaml ``iters_w``
POINTPWC_SMOOTH_K = 9


def default_iteration_weights(n: int) -> tuple[float, ...]:
    """1 for a single prediction; FedRSU's 0.5 for the coarse flow and 0.3 per refinement otherwise."""
    if n == 1:
        return (1.0,)
    return (REFERENCE_ITERATION_WEIGHTS[0],) + (REFERENCE_ITERATION_WEIGHTS[1],) * (n - 1)


def _nearest(src: torch.Tensor, dst: torch.Tensor, squared: bool) -> torch.Tensor:
    return ops.nearest_distance(src, dst, squared=squared)


def chamfer_loss(pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None, variant: str = "paper"
                 ) -> torch.Tensor:
    """Chamfer loss between predicted points (B, N, 3) and the target cloud (B, M, 3); see the module doc."""
    if variant == "reference":
        fwd = _nearest(pred, target, squared=False)
        if weights is not None:
            return ((fwd * weights).sum(-1) / weights.sum(-1).clamp_min(1e-12)).mean()
        return (fwd.mean(-1) + _nearest(target, pred, squared=False).mean(-1)).mean()
    if variant not in ("paper", "bidirectional", "pointpwc"):
        raise ValueError(f"unknown chamfer variant '{variant}'")
    fwd = _nearest(pred, target, squared=True)
    if weights is not None:
        fwd = fwd * weights
    reduce = (lambda d: d.sum(-1)) if variant == "pointpwc" else (lambda d: d.mean(-1))  # noqa: E731
    loss = reduce(fwd)
    if variant != "paper":
        loss = loss + reduce(_nearest(target, pred, squared=True))
    return loss.mean()


@dataclass
class Neighbourhoods:
    """Neighbour indices of pc1 (and pc2 for the Laplacian) shared by every prediction of a batch."""

    knn: torch.Tensor | None = None  # (B, N, k)
    ball: torch.Tensor | None = None  # (B, N, k)
    lap1: torch.Tensor | None = None  # (B, N, lap_k), pc1 in pc1
    lap2_target: torch.Tensor | None = None  # (B, M, 3) Laplacian of pc2


def _replace_far(pc: torch.Tensor, idx: torch.Tensor, radius: float | None, self_idx: torch.Tensor) -> torch.Tensor:
    if radius is None:
        return idx
    d = (ops.gather(pc, idx) - pc.unsqueeze(2)).norm(dim=-1)
    return torch.where(d > radius, self_idx, idx)


def laplacian(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Discrete Laplacian (B, N, 3): mean of (q_j - p) over the k-1 non-self slots of ``idx`` (self first)."""
    return (ops.gather(points, idx) - points.unsqueeze(2)).sum(2) / (idx.shape[-1] - 1)


def neighbourhoods(pc1: torch.Tensor, pc2: torch.Tensor, cfg: LossConfig) -> Neighbourhoods:
    """The neighbour sets ``cfg`` needs, computed once per batch (they depend on the inputs only)."""
    n = pc1.shape[1]
    out = Neighbourhoods()
    self_idx = torch.arange(n).view(1, n, 1).expand(pc1.shape[0], n, 1)
    if cfg.smoothness == "knn":
        k = min(cfg.smooth_k + 1, n)
        out.knn = _replace_far(pc1, ops.knn(pc1, pc1, k)[..., 1:] if k > 1 else ops.knn(pc1, pc1, 1), cfg.smooth_radius,
                               self_idx)
    elif cfg.smoothness == "reference":
        out.knn = _replace_far(pc1, ops.knn(pc1, pc1, min(cfg.ref_knn_k, n)), cfg.ref_knn_radius, self_idx)
        out.ball = ops.ball_query(pc1, pc1, cfg.ref_ball_radius, cfg.ref_ball_k)
    else:
        out.knn = ops.knn(pc1, pc1, min(POINTPWC_SMOOTH_K, n))
    if cfg.beta_lap > 0:
        out.lap1 = ops.knn(pc1, pc1, min(cfg.lap_k, n))
        out.lap2_target = laplacian(pc2, ops.knn(pc2, pc2, min(cfg.lap_k, pc2.shape[1])))
    return out


def smoothness_loss(flow: torch.Tensor, nbrs: Neighbourhoods, cfg: LossConfig) -> torch.Tensor:
    """The configured smoothness term of one flow prediction (B, N, 3)."""
    diff = flow.unsqueeze(2) - ops.gather(flow, nbrs.knn)
    if cfg.smoothness == "knn":
        return (diff * diff).sum(-1).mean()
    if cfg.smoothness == "reference":
        ball = flow.unsqueeze(2) - ops.gather(flow, nbrs.ball)
        return cfg.ref_knn_weight * diff.abs().sum(-1).mean() + cfg.ref_ball_weight * ball.abs().sum(-1).mean()
    norms = torch.sqrt((diff * diff).sum(-1) + 1e-20)
    return (norms.sum(-1) / (POINTPWC_SMOOTH_K - 1)).sum(-1).mean()


def laplacian_loss(pc1: torch.Tensor, pc2: torch.Tensor, flow: torch.Tensor, nbrs: Neighbourhoods, cfg: LossConfig
                   ) -> torch.Tensor:
    """PointPWC-Net's curvature term for one prediction (see the module doc)."""
    warped = pc1 + flow
    lap_warped = laplacian(warped, nbrs.lap1)
    idx = ops.knn(warped, pc2, min(cfg.lap_interp_k, pc2.shape[1]))
    d2 = ((ops.gather(pc2, idx) - warped.unsqueeze(2)) ** 2).sum(-1)
    w = 1.0 / (d2 + 1e-8)
    lap_target = ops.interpolate(nbrs.lap2_target, idx, w / w.sum(-1, keepdim=True))
    return ((lap_target - lap_warped) ** 2).sum(-1).mean()


def chamfer_weights(static_prob: torch.Tensor | None, cfg: LossConfig) -> torch.Tensor | None:
    if static_prob is None:
        return None
    return static_prob if cfg.static_weighting == "static" else 1.0 - static_prob


def _checked_iteration_weights(cfg: LossConfig, n: int) -> tuple[float, ...]:
    weights = cfg.iteration_weights or default_iteration_weights(n)
    if len(weights) != n:
        raise ValueError(f"loss.iteration_weights has {len(weights)} entries but the model returned {n} predictions")
    return weights


def supervised_epe_loss(flows: list[torch.Tensor], gt_flow: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """Iteration-weighted mean end-point error of the predictions against labels (B, N, 3); see the module doc."""
    weights = _checked_iteration_weights(cfg, len(flows))
    return sum(w * (flow - gt_flow).norm(dim=-1).mean() for w, flow in zip(weights, flows))


def self_supervised_loss(
    pc1: torch.Tensor,
    pc2: torch.Tensor,
    flows: list[torch.Tensor],
    cfg: LossConfig,
    static_prob: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Eq. (3) summed over the model's predictions with the iteration weights.

    Returns the loss and the final prediction's terms ``{"chamfer", "smoothness"}`` (and
    ``"laplacian"`` when ``beta_lap`` > 0) as floats.
    """
    weights = _checked_iteration_weights(cfg, len(flows))
    nbrs = neighbourhoods(pc1, pc2, cfg)
    w_ch = chamfer_weights(static_prob, cfg)
    total = pc1.new_zeros(())
    parts: dict[str, float] = {}
    for w, flow in zip(weights, flows):
        ch = chamfer_loss(pc1 + flow, pc2, w_ch, cfg.chamfer)
        reg = smoothness_loss(flow, nbrs, cfg)
        term = cfg.beta_ch * ch + cfg.beta_reg * reg
        parts = {"chamfer": float(ch.detach()), "smoothness": float(reg.detach())}
        if cfg.beta_lap > 0:
            lap = laplacian_loss(pc1, pc2, flow, nbrs, cfg)
            term = term + cfg.beta_lap * lap
            parts["laplacian"] = float(lap.detach())
        total = total + w * term
    return total, parts
