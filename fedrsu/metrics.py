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

Aggregation: per pair over its points; per client as the plain mean over its pairs
(:class:`MetricSums`, as the reference's AverageMeter); :func:`union` pools the pairs of
several clients (the reference's size-weighted mean); :func:`client_mean` is the
unweighted mean over clients (the reference's "mean result");
:func:`personalized_summary` gives mean / std / improved ratio over clients (Table 4).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

REL_EPS = 1e-10
DYNAMIC_THRESHOLD = 0.05
METRIC_NAMES = ("epe3d", "accs", "accr", "outliers")
LOWER_IS_BETTER = ("epe3d", "outliers")


def point_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None, eps: float = REL_EPS) -> dict[str, float]:
    """Metrics of one pair; ``pred``/``gt`` are (N, 3); ``mask`` (N,) bool selects points (all if None).

    An empty selection gives NaN for every metric (skipped by :class:`MetricSums`).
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


@dataclass
class MetricSums:
    """Sums of per-pair metrics and counts; merge across clients for a union average.

    NaN entries (e.g. a pair without moving points for ``*_dyn``) are skipped per key.
    """

    sums: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    def add(self, metrics: dict[str, float]) -> None:
        for k, v in metrics.items():
            if np.isfinite(v):
                self.sums[k] = self.sums.get(k, 0.0) + float(v)
                self.counts[k] = self.counts.get(k, 0) + 1

    def merge(self, other: "MetricSums") -> "MetricSums":
        out = MetricSums(dict(self.sums), dict(self.counts))
        for k, v in other.sums.items():
            out.sums[k] = out.sums.get(k, 0.0) + v
            out.counts[k] = out.counts.get(k, 0) + other.counts[k]
        return out

    def means(self) -> dict[str, float]:
        return {k: self.sums[k] / self.counts[k] for k in self.sums if self.counts[k] > 0}

    @property
    def num_pairs(self) -> int:
        return self.counts.get("epe3d", 0)

    def to_dict(self) -> dict:
        return {"sums": dict(self.sums), "counts": dict(self.counts)}

    @classmethod
    def from_dict(cls, d: dict) -> "MetricSums":
        return cls(dict(d["sums"]), {k: int(v) for k, v in d["counts"].items()})


def union(parts: list[MetricSums]) -> MetricSums:
    """Pool the pairs of several clients (each pair weighs the same)."""
    out = MetricSums()
    for p in parts:
        out = out.merge(p)
    return out


def client_mean(parts: Mapping[str, MetricSums]) -> dict[str, float]:
    """Unweighted mean over clients of each client's per-pair mean (clients without a value are skipped)."""
    per_client = [p.means() for p in parts.values()]
    keys = sorted({k for m in per_client for k in m})
    return {k: float(np.mean([m[k] for m in per_client if k in m])) for k in keys}


def personalized_summary(per_client: dict[str, dict[str, float]], baseline: dict[str, dict[str, float]] | None = None) -> dict[str, float]:
    """pFL protocol (paper Table 4): mean and std over clients, and the improved ratio.

    The improved ratio is the share of clients whose metric is better than their
    ``baseline`` (Local) value: lower for epe3d/outliers, higher for accs/accr.
    """
    out: dict[str, float] = {}
    ids = sorted(per_client)
    for name in METRIC_NAMES:
        values = np.array([per_client[c][name] for c in ids if name in per_client[c]])
        if len(values) == 0:
            continue
        out[f"{name}_mean"] = float(values.mean())
        out[f"{name}_std"] = float(values.std())
        if baseline:
            lower_better = name in LOWER_IS_BETTER
            better = [
                (per_client[c][name] < baseline[c][name]) if lower_better else (per_client[c][name] > baseline[c][name])
                for c in ids
                if c in baseline and name in baseline[c]
            ]
            if better:
                out[f"{name}_improved_ratio"] = float(np.mean(better))
    return out
