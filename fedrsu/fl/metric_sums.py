"""Summing evaluation metrics over pairs and clients, as FedRSU's evaluation protocol does (paper Sec. V-A).

Per client: the plain mean over its pairs (:class:`MetricSums`, the reference's AverageMeter);
:func:`union` pools the pairs of several clients (the reference's size-weighted mean);
:func:`client_mean` is the unweighted mean over clients (the reference's "mean result");
:func:`personalized_summary` gives mean / std / improved ratio over clients (Table 4).
Task-agnostic: a metric is a name and a number (the scene-flow ones are
:func:`fedrsu.sceneflow.metrics.pair_metrics`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from fedrsu.common.tracking_schema import LOWER_IS_BETTER, METRIC_NAMES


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
        return self.counts.get(METRIC_NAMES[0], 0)  # every scored pair has the first metric (epe3d)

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
