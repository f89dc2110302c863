"""Scene-flow metrics as the paper (Sec. V-A) and the reference code define them.

Per point: epe = ||f_pred - f_gt||_2 and rel = epe / (||f_gt||_2 + eps).
- epe3d: mean epe (m)
- accs: share of points with epe < 0.05 m or rel < 5 %
- accr: share with epe < 0.10 m or rel < 10 %
- outliers: share with epe > 0.30 m or rel > 10 %

The relative-error epsilon is ``REL_EPS`` = 1e-10, FedRSU's ``utils/eval_util.py``, so
the paper's numbers are reproducible. With so small an eps a point whose true flow is 0
counts as accurate only through the absolute thresholds and as an outlier whenever its
error exceeds ~1e-11 m. FlowStep3D and PointPWC-Net use 1e-4 (pass ``eps=1e-4``).

The reference evaluates every sampled pc1 point (no mask). Optional masks restrict a
pair's metrics to a subset: ``tracked`` (points inside tracked boxes, FedRSU's
``mask1_tracks_flow``), ``valid`` (e.g. Argoverse 2's ``is_valid``) and ``dynamic``
(moving points). :func:`pair_metrics` always adds the moving-points-only ``*_dyn``
metrics, since static points dominate RSU scenes; by default a point moves when
||f_gt|| >= 0.05 m (Argoverse 2's threshold; for a static RSU the ego flow is zero; a
moving sensor should pass its own ``dynamic`` mask, e.g. ||f_gt - f_ego|| >= 0.05 m).

A pair's metrics are means over its points; how they are summed over pairs and clients (the
reference's AverageMeter, union and "mean result", the pFL summary of Table 4) is the FL engine's
business: :mod:`fedrsu.fl.metric_sums`. The metric names and which direction is better are the
tracking schema's (:data:`fedrsu.common.tracking_schema.METRIC_NAMES`).
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from fedrsu.common.tracking_schema import METRIC_NAMES

REL_EPS = 1e-10
DYNAMIC_THRESHOLD = 0.05


def point_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None, eps: float = REL_EPS) -> dict[str, float]:
    """Metrics of one pair; ``pred``/``gt`` are (N, 3); ``mask`` (N,) bool selects points (all if None).

    An empty selection gives NaN for every metric (skipped by :class:`fedrsu.fl.metric_sums.MetricSums`).
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 2 or pred.shape[1] != 3:
        raise ValueError(f"pred and gt must both be (N, 3), got {pred.shape} and {gt.shape}")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (len(gt),):
            raise ValueError(f"mask must be ({len(gt)},) bool, got shape {mask.shape}")
        pred, gt = pred[mask], gt[mask]
    if len(gt) == 0:
        return {k: float("nan") for k in METRIC_NAMES}
    epe = np.linalg.norm(pred - gt, axis=-1)
    rel = epe / (np.linalg.norm(gt, axis=-1) + eps)
    return {
        "epe3d": float(epe.mean()),
        "accs": float(((epe < 0.05) | (rel < 0.05)).mean()),
        "accr": float(((epe < 0.10) | (rel < 0.10)).mean()),
        "outliers": float(((epe > 0.30) | (rel > 0.10)).mean()),
    }


def dynamic_mask(gt: np.ndarray, threshold: float = DYNAMIC_THRESHOLD) -> np.ndarray:
    """Moving points of a static sensor: ||f_gt|| >= ``threshold`` (m per frame)."""
    return np.linalg.norm(np.asarray(gt, dtype=np.float64), axis=-1) >= threshold


def pair_metrics(pred: np.ndarray, gt: np.ndarray, masks: Mapping[str, np.ndarray] | None = None,
                 dynamic: np.ndarray | None = None, eps: float = REL_EPS) -> dict[str, float]:
    """All-point metrics, moving-point ``*_dyn`` metrics and ``*_<name>`` for every extra mask.

    ``dynamic`` overrides the default moving-point mask (:func:`dynamic_mask`). A mask
    named ``valid`` restricts *every* metric of the pair (all-point, dynamic and the other
    masks) to the valid points, as Argoverse 2 evaluates only ``is_valid`` points.
    """
    masks = dict(masks or {})
    n = len(np.asarray(gt))
    valid = np.asarray(masks.pop("valid"), dtype=bool) if "valid" in masks else np.ones(n, dtype=bool)
    dyn = dynamic_mask(gt) if dynamic is None else np.asarray(dynamic, dtype=bool)
    out = point_metrics(pred, gt, valid, eps)
    out.update({f"{k}_dyn": v for k, v in point_metrics(pred, gt, valid & dyn, eps).items()})
    for name, mask in masks.items():
        out.update({f"{k}_{name}": v for k, v in point_metrics(pred, gt, valid & np.asarray(mask, dtype=bool), eps).items()})
    return out
