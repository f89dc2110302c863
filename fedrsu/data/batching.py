"""Point sampling and batching of scene-flow pairs into tensors."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np
import torch

from fedrsu.data.pairs import ScenePair


@dataclass
class Batch:
    """A batch of sampled pairs, each centred on its pc1 centroid (flow is unchanged)."""

    pc1: torch.Tensor  # (B, N, 3)
    pc2: torch.Tensor  # (B, N, 3)
    flow: torch.Tensor | None = None  # (B, N, 3) ground truth
    static_prob: torch.Tensor | None = None  # (B, N) in [0, 1]; 1 where not valid
    static_valid: torch.Tensor | None = None  # (B, N) bool
    tracked: torch.Tensor | None = None  # (B, N) bool

    @property
    def size(self) -> int:
        return self.pc1.shape[0]


def sample_indices(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """``k`` indices into ``n`` points: without replacement, padded by resampling when n < k."""
    if n >= k:
        return rng.choice(n, k, replace=False)
    return np.concatenate([rng.permutation(n), rng.choice(n, k - n, replace=True)])


def sample_pair(pair: ScenePair, n_points: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    i1 = sample_indices(len(pair.pc1), n_points, rng)
    i2 = sample_indices(len(pair.pc2), n_points, rng)
    centre = pair.pc1.mean(axis=0, dtype=np.float64).astype(np.float32)
    out = {"pc1": pair.pc1[i1] - centre, "pc2": pair.pc2[i2] - centre}
    if pair.flow is not None:
        out["flow"] = pair.flow[i1]
    if pair.tracked1 is not None:
        out["tracked"] = pair.tracked1[i1]
    if pair.static_prob is not None:
        valid = pair.static_valid[i1] if pair.static_valid is not None else np.ones(n_points, bool)
        out["static_valid"] = valid
        out["static_prob"] = np.where(valid, pair.static_prob[i1], 1.0).astype(np.float32)
    return out


def collate(samples: list[dict[str, np.ndarray]]) -> Batch:
    def stack(key: str) -> torch.Tensor | None:
        if not all(key in s for s in samples):
            return None
        return torch.from_numpy(np.stack([s[key] for s in samples]))

    if any("static_prob" in s for s in samples):  # pooled data: pairs without a camera count as static-agnostic
        n = samples[0]["pc1"].shape[0]
        for s in samples:
            s.setdefault("static_prob", np.ones(n, np.float32))
            s.setdefault("static_valid", np.zeros(n, bool))
    return Batch(pc1=stack("pc1"), pc2=stack("pc2"), flow=stack("flow"), static_prob=stack("static_prob"),
                 static_valid=stack("static_valid"), tracked=stack("tracked"))


def iterate_batches(
    pairs: list[ScenePair], batch_size: int, n_points: int, rng: np.random.Generator, shuffle: bool = True
) -> Iterator[Batch]:
    """One pass over ``pairs`` (an epoch), sampling ``n_points`` per cloud."""
    order = rng.permutation(len(pairs)) if shuffle else np.arange(len(pairs))
    for start in range(0, len(order), batch_size):
        chunk = order[start: start + batch_size]
        yield collate([sample_pair(pairs[i], n_points, rng) for i in chunk])
