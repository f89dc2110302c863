"""Scene-flow metrics as the paper (Sec. V-A) and the reference code define them.

Per point: epe = ||f_pred - f_gt||_2 and rel = epe / (||f_gt||_2 + eps), eps = 1e-10
(reference ``utils/eval_util.py``; with so small an eps a zero-flow point counts as
accurate only through the absolute threshold).
- epe3d: mean epe (m)
- accs: share of points with epe < 0.05 m or rel < 5 %
- accr: share with epe < 0.10 m or rel < 10 %
- outliers: share with epe > 0.30 m or rel > 10 %
Computed per pair over the sampled points, then averaged per client (plain mean over
pairs) or over the union of several clients' pairs. The ``*_dyn`` variants use only
moving points (||f_gt|| >= 0.05 m, the Argoverse 2 definition), since static points
dominate RSU scenes.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

REL_EPS = 1e-10
DYNAMIC_THRESHOLD = 0.05
METRIC_NAMES = ("epe3d", "accs", "accr", "outliers")


def point_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None, eps: float = REL_EPS) -> dict[str, float]:
    """Metrics of one pair; ``pred``/``gt`` are (N, 3); ``mask`` selects points (all if None)."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if mask is not None:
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


def pair_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """All-point and moving-point metrics of one pair."""
    out = point_metrics(pred, gt)
    dyn = np.linalg.norm(np.asarray(gt), axis=-1) >= DYNAMIC_THRESHOLD
    out.update({f"{k}_dyn": v for k, v in point_metrics(pred, gt, dyn).items()})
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
    out = MetricSums()
    for p in parts:
        out = out.merge(p)
    return out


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
            lower_better = name in ("epe3d", "outliers")
            better = [
                (per_client[c][name] < baseline[c][name]) if lower_better else (per_client[c][name] > baseline[c][name])
                for c in ids
                if c in baseline and name in baseline[c]
            ]
            if better:
                out[f"{name}_improved_ratio"] = float(np.mean(better))
    return out
